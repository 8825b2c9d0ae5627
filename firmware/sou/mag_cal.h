/* Magnetometer hard- and soft-iron correction, per sensor: m_cal = SOFT * (m - OFFSET), in µT,
 * in the sensor's accelerometer/gyro frame (AK8963 axes already mapped: x = HY, y = HX, z = -HZ).
 * This committed default is the identity (no correction). Generate a real one from a figure-8
 * recording with `mocap-process magcal RAW -o mag_cal.h` (crates/mocap-magcal); see ../README.md. */
#ifndef SOU_MAG_CAL_H
#define SOU_MAG_CAL_H
#define MAG_CAL_VERSION 1
/* sensor 0: MPU-9250 at 0x68 (AD0 -> GND, node NX_0) */
#define MAG_CAL_0_OFFSET { 0.0f, 0.0f, 0.0f }
#define MAG_CAL_0_SOFT { { 1.0f, 0.0f, 0.0f }, { 0.0f, 1.0f, 0.0f }, { 0.0f, 0.0f, 1.0f } }
/* sensor 1: MPU-9250 at 0x69 (AD0 -> 3V3, node NX_1) */
#define MAG_CAL_1_OFFSET { 0.0f, 0.0f, 0.0f }
#define MAG_CAL_1_SOFT { { 1.0f, 0.0f, 0.0f }, { 0.0f, 1.0f, 0.0f }, { 0.0f, 0.0f, 1.0f } }
#endif
