// Madgwick MARG/IMU orientation filter in float: the "paper" mode of the Rust core
// (crates/mocap-fusion, Mode::Paper), transcribed operation by operation so that a host build
// reproduces it. Plain C++ (no Arduino headers): compiled for the AVR and, by the host tests, with g++.
//
// Conventions (as the Rust core): quaternion w first, q maps sensor -> earth, earth frame NWU
// (x magnetic north, y west, z up). Gyro in rad/s; accelerometer and magnetometer in any unit
// (they are normalised); dt in seconds, per update.
#ifndef SOU_MADGWICK_H
#define SOU_MADGWICK_H

#include <stdint.h>

struct Quatf {
  float w, x, y, z;
};

// What an update did (the Rust core's UpdateKind).
enum {
  MW_MARG = 0,        // gyro + accelerometer + magnetometer correction
  MW_IMU = 1,         // gyro + accelerometer (also: magnetometer unusable)
  MW_GYRO_ONLY = 2,   // accelerometer unusable: gyro integration only
  MW_SKIP_DT = 3,     // dt NaN or <= 0: nothing changed
  MW_SKIP_GYRO = 4,   // gyro NaN/inf: nothing changed
  MW_SKIP_NONFINITE = 5  // result not a finite non-zero quaternion: previous state kept
};

struct Madgwick {
  Quatf q;
  float beta;
  float max_dt;  // larger dt values are clamped to this (default 1 s)
};

void mw_init(Madgwick *f, float beta);
// Sets q normalised; returns false (state unchanged) if q is zero or not finite.
bool mw_set_quaternion(Madgwick *f, Quatf q);
uint8_t mw_update_imu(Madgwick *f, const float gyr[3], const float acc[3], float dt);
// mag may be 0 (IMU update).
uint8_t mw_update_marg(Madgwick *f, const float gyr[3], const float acc[3], const float *mag, float dt);

// Initial orientation from one accelerometer + magnetometer sample (Rust: from_acc_mag).
bool mw_from_acc_mag(const float acc[3], const float mag[3], Quatf *out);
// From the accelerometer alone, ZYX yaw 0 (Rust: from_acc).
bool mw_from_acc(const float acc[3], Quatf *out);

// The Arduino MadgwickAHRS library's angles in degrees (Rust: ArduinoAngles):
// roll, pitch, and yaw = getYaw() = ZYX yaw + 180.
void mw_arduino_angles(Quatf q, float *roll, float *pitch, float *yaw);

#endif
