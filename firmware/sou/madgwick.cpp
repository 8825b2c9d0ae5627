// See madgwick.h. Every expression mirrors crates/mocap-fusion/src/{filter,quat,init,angles}.rs
// (Mode::Paper), in the same order of operations, so the host build is bit-for-bit comparable.
#include "madgwick.h"

#include <math.h>
#include <string.h>

namespace {

const float ZERO = 0.0f, HALF = 0.5f, ONE = 1.0f, TWO = 2.0f, FOUR = 4.0f;

// Finite: the exponent field is not all ones (a bit test; cheap on the AVR, no float call).
inline bool fin(float v) {
  uint32_t b;
  memcpy(&b, &v, 4);
  return (b & 0x7F800000UL) != 0x7F800000UL;
}

inline bool usable3(const float a[3]) {
  if (!(fin(a[0]) && fin(a[1]) && fin(a[2]))) return false;
  float n2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
  return n2 > ZERO && fin(n2);
}

inline bool qfin(const Quatf &q) { return fin(q.w) && fin(q.x) && fin(q.y) && fin(q.z); }

inline Quatf qmul(const Quatf &a, const Quatf &b) {
  Quatf r;
  r.w = a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z;
  r.x = a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y;
  r.y = a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x;
  r.z = a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w;
  return r;
}

inline Quatf qconj(const Quatf &q) {
  Quatf r = {q.w, -q.x, -q.y, -q.z};
  return r;
}

// Unit quaternion or false (Rust: Quat::normalized).
bool qnormalized(const Quatf &q, Quatf *out) {
  float n2 = q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z;
  if (!(n2 > ZERO) || !fin(n2)) return false;
  float r = ONE / sqrtf(n2);
  Quatf s = {q.w * r, q.x * r, q.y * r, q.z * r};
  if (!qfin(s)) return false;
  *out = s;
  return true;
}

void q_dot(const Quatf &q, const float g[3], float qd[4]) {
  float q0 = q.w, q1 = q.x, q2 = q.y, q3 = q.z;
  float gx = g[0], gy = g[1], gz = g[2];
  qd[0] = HALF * (-q1 * gx - q2 * gy - q3 * gz);
  qd[1] = HALF * (q0 * gx + q2 * gz - q3 * gy);
  qd[2] = HALF * (q0 * gy - q1 * gz + q3 * gx);
  qd[3] = HALF * (q0 * gz + q1 * gy - q2 * gx);
}

Quatf integrate(const Quatf &q, const float qd[4], float dt) {
  float q0 = q.w, q1 = q.x, q2 = q.y, q3 = q.z;
  q0 += qd[0] * dt;
  q1 += qd[1] * dt;
  q2 += qd[2] * dt;
  q3 += qd[3] * dt;
  float recip = ONE / sqrtf(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3);
  Quatf r = {q0 * recip, q1 * recip, q2 * recip, q3 * recip};
  return r;
}

void apply_step(float qd[4], const float s[4], float beta) {
  float n2 = s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + s[3] * s[3];
  if (!(n2 > ZERO) || !fin(n2)) return;
  float recip = ONE / sqrtf(n2);
  float s0 = s[0] * recip, s1 = s[1] * recip, s2 = s[2] * recip, s3 = s[3] * recip;
  qd[0] -= beta * s0;
  qd[1] -= beta * s1;
  qd[2] -= beta * s2;
  qd[3] -= beta * s3;
}

void unit3(const float v[3], float out[3]) {
  float recip = ONE / sqrtf(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
  out[0] = v[0] * recip;
  out[1] = v[1] * recip;
  out[2] = v[2] * recip;
}

Quatf paper_imu(const Quatf &q, const float g[3], const float acc[3], float beta, float dt) {
  float qd[4];
  q_dot(q, g, qd);
  float a[3];
  unit3(acc, a);
  float q1 = q.w, q2 = q.x, q3 = q.y, q4 = q.z;
  float f0 = TWO * (q2 * q4 - q1 * q3) - a[0];
  float f1 = TWO * (q1 * q2 + q3 * q4) - a[1];
  float f2 = TWO * (HALF - q2 * q2 - q3 * q3) - a[2];
  float s[4];
  s[0] = -TWO * q3 * f0 + TWO * q2 * f1;
  s[1] = TWO * q4 * f0 + TWO * q1 * f1 - FOUR * q2 * f2;
  s[2] = -TWO * q1 * f0 + TWO * q4 * f1 - FOUR * q3 * f2;
  s[3] = TWO * q2 * f0 + TWO * q3 * f1;
  apply_step(qd, s, beta);
  return integrate(q, qd, dt);
}

Quatf paper_marg(const Quatf &q, const float g[3], const float acc[3], const float mag[3], float beta,
                 float dt) {
  float qd[4];
  q_dot(q, g, qd);
  float a[3], m[3];
  unit3(acc, a);
  unit3(mag, m);
  // h = q (x) m (x) q*, b = [|h_xy|, 0, h_z]
  Quatf mq = {ZERO, m[0], m[1], m[2]};
  Quatf p = qmul(qmul(q, mq), qconj(q));
  float h0 = p.x, h1 = p.y, h2 = p.z;
  float bx = sqrtf(h0 * h0 + h1 * h1) * ONE;
  float bz = h2 * ONE;
  float q1 = q.w, q2 = q.x, q3 = q.y, q4 = q.z;
  float f[6];
  f[0] = TWO * (q2 * q4 - q1 * q3) - a[0];
  f[1] = TWO * (q1 * q2 + q3 * q4) - a[1];
  f[2] = TWO * (HALF - q2 * q2 - q3 * q3) - a[2];
  f[3] = TWO * bx * (HALF - q3 * q3 - q4 * q4) + TWO * bz * (q2 * q4 - q1 * q3) - m[0];
  f[4] = TWO * bx * (q2 * q3 - q1 * q4) + TWO * bz * (q1 * q2 + q3 * q4) - m[1];
  f[5] = TWO * bx * (q1 * q3 + q2 * q4) + TWO * bz * (HALF - q2 * q2 - q3 * q3) - m[2];
  float j[6][4] = {
      {-TWO * q3, TWO * q4, -TWO * q1, TWO * q2},
      {TWO * q2, TWO * q1, TWO * q4, TWO * q3},
      {ZERO, -FOUR * q2, -FOUR * q3, ZERO},
      {-TWO * bz * q3, TWO * bz * q4, -FOUR * bx * q3 - TWO * bz * q1, -FOUR * bx * q4 + TWO * bz * q2},
      {-TWO * bx * q4 + TWO * bz * q2, TWO * bx * q3 + TWO * bz * q1, TWO * bx * q2 + TWO * bz * q4,
       -TWO * bx * q1 + TWO * bz * q3},
      {TWO * bx * q3, TWO * bx * q4 - FOUR * bz * q2, TWO * bx * q1 - FOUR * bz * q3, TWO * bx * q2},
  };
  float s[4];
  for (uint8_t c = 0; c < 4; c++) {
    float sum = ZERO;
    for (uint8_t r = 0; r < 6; r++) sum += j[r][c] * f[r];
    s[c] = sum;
  }
  apply_step(qd, s, beta);
  return integrate(q, qd, dt);
}

Quatf gyro_only(const Quatf &q, const float g[3], float dt) {
  float qd[4];
  q_dot(q, g, qd);
  return integrate(q, qd, dt);
}

// false: skip (dt NaN or <= 0); else *dt clamped to max_dt.
inline bool check_dt(const Madgwick *f, float *dt) {
  if (!(*dt > ZERO)) return false;
  if (*dt > f->max_dt) *dt = f->max_dt;
  return true;
}

uint8_t commit(Madgwick *f, const Quatf &q, uint8_t kind) {
  float n2 = q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z;
  if (qfin(q) && n2 > ZERO && fin(n2)) {
    f->q = q;
    return kind;
  }
  return MW_SKIP_NONFINITE;
}

inline void cross(const float a[3], const float b[3], float out[3]) {
  float r0 = a[1] * b[2] - a[2] * b[1];
  float r1 = a[2] * b[0] - a[0] * b[2];
  float r2 = a[0] * b[1] - a[1] * b[0];
  out[0] = r0;
  out[1] = r1;
  out[2] = r2;
}

bool normalize3(const float a[3], float out[3]) {
  if (!(fin(a[0]) && fin(a[1]) && fin(a[2]))) return false;
  float n2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
  if (!(n2 > ZERO) || !fin(n2)) return false;
  float r = ONE / sqrtf(n2);
  float v0 = a[0] * r, v1 = a[1] * r, v2 = a[2] * r;
  if (!(fin(v0) && fin(v1) && fin(v2))) return false;
  out[0] = v0;
  out[1] = v1;
  out[2] = v2;
  return true;
}

// Shepperd's method, rows m[0..2]; normalised, w >= 0 (Rust: Quat::from_rotation_matrix).
Quatf from_rotation_matrix(const float m[3][3]) {
  float tr = m[0][0] + m[1][1] + m[2][2];
  Quatf q;
  if (tr > ZERO) {
    float s = sqrtf(tr + ONE) * TWO;
    q.w = s / FOUR;
    q.x = (m[2][1] - m[1][2]) / s;
    q.y = (m[0][2] - m[2][0]) / s;
    q.z = (m[1][0] - m[0][1]) / s;
  } else if (m[0][0] > m[1][1] && m[0][0] > m[2][2]) {
    float s = sqrtf(ONE + m[0][0] - m[1][1] - m[2][2]) * TWO;
    q.w = (m[2][1] - m[1][2]) / s;
    q.x = s / FOUR;
    q.y = (m[0][1] + m[1][0]) / s;
    q.z = (m[0][2] + m[2][0]) / s;
  } else if (m[1][1] > m[2][2]) {
    float s = sqrtf(ONE + m[1][1] - m[0][0] - m[2][2]) * TWO;
    q.w = (m[0][2] - m[2][0]) / s;
    q.x = (m[0][1] + m[1][0]) / s;
    q.y = s / FOUR;
    q.z = (m[1][2] + m[2][1]) / s;
  } else {
    float s = sqrtf(ONE + m[2][2] - m[0][0] - m[1][1]) * TWO;
    q.w = (m[1][0] - m[0][1]) / s;
    q.x = (m[0][2] + m[2][0]) / s;
    q.y = (m[1][2] + m[2][1]) / s;
    q.z = s / FOUR;
  }
  Quatf n;
  if (!qnormalized(q, &n)) {
    n.w = ONE;
    n.x = n.y = n.z = ZERO;
  }
  if (n.w < ZERO) {
    n.w = -n.w;
    n.x = -n.x;
    n.y = -n.y;
    n.z = -n.z;
  }
  return n;
}

}  // namespace

void mw_init(Madgwick *f, float beta) {
  f->q.w = ONE;
  f->q.x = f->q.y = f->q.z = ZERO;
  f->beta = beta;
  f->max_dt = 1.0f;
}

bool mw_set_quaternion(Madgwick *f, Quatf q) {
  Quatf n;
  if (!qnormalized(q, &n)) return false;
  f->q = n;
  return true;
}

uint8_t mw_update_imu(Madgwick *f, const float gyr[3], const float acc[3], float dt) {
  if (!check_dt(f, &dt)) return MW_SKIP_DT;
  if (!(fin(gyr[0]) && fin(gyr[1]) && fin(gyr[2]))) return MW_SKIP_GYRO;
  if (usable3(acc)) return commit(f, paper_imu(f->q, gyr, acc, f->beta, dt), MW_IMU);
  return commit(f, gyro_only(f->q, gyr, dt), MW_GYRO_ONLY);
}

uint8_t mw_update_marg(Madgwick *f, const float gyr[3], const float acc[3], const float *mag, float dt) {
  if (mag == 0 || !usable3(mag)) return mw_update_imu(f, gyr, acc, dt);
  if (!check_dt(f, &dt)) return MW_SKIP_DT;
  if (!(fin(gyr[0]) && fin(gyr[1]) && fin(gyr[2]))) return MW_SKIP_GYRO;
  if (usable3(acc)) return commit(f, paper_marg(f->q, gyr, acc, mag, f->beta, dt), MW_MARG);
  return commit(f, gyro_only(f->q, gyr, dt), MW_GYRO_ONLY);
}

bool mw_from_acc_mag(const float acc[3], const float mag[3], Quatf *out) {
  float m[3][3];
  if (!normalize3(acc, m[2])) return false;  // z: up
  float c[3];
  cross(m[2], mag, c);
  if (!normalize3(c, m[1])) return false;  // y: west
  cross(m[1], m[2], m[0]);                 // x: north
  *out = from_rotation_matrix(m);
  return true;
}

bool mw_from_acc(const float acc[3], Quatf *out) {
  float z[3];
  if (!normalize3(acc, z)) return false;
  const float north[3] = {ONE, ZERO, ZERO};
  if (mw_from_acc_mag(acc, north, out)) return true;
  // x axis vertical: the sensor's y axis points west.
  float y0[3] = {ZERO - z[1] * z[0], ONE - z[1] * z[1], ZERO - z[1] * z[2]};
  float m[3][3];
  if (!normalize3(y0, m[1])) return false;
  m[2][0] = z[0];
  m[2][1] = z[1];
  m[2][2] = z[2];
  cross(m[1], m[2], m[0]);
  *out = from_rotation_matrix(m);
  return true;
}

void mw_arduino_angles(Quatf q, float *roll, float *pitch, float *yaw) {
  float q0 = q.w, q1 = q.x, q2 = q.y, q3 = q.z;
  float r = atan2f(q0 * q1 + q2 * q3, HALF - q1 * q1 - q2 * q2);
  float s = -TWO * (q1 * q3 - q0 * q2);
  if (s < -ONE) s = -ONE;
  else if (s > ONE) s = ONE;
  float p = asinf(s);
  float y = atan2f(q1 * q2 + q0 * q3, HALF - q2 * q2 - q3 * q3);
  const float k = 57.29578f;
  *roll = r * k;
  *pitch = p * k;
  *yaw = y * k + 180.0f;
}
