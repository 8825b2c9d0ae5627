#include "souline.h"

#include <string.h>

uint16_t sou_crc16(const char *data, size_t len) {
  uint16_t crc = 0xFFFF;
  for (size_t i = 0; i < len; i++) {
    crc ^= (uint16_t)((uint8_t)data[i]) << 8;
    for (uint8_t b = 0; b < 8; b++) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
  }
  return crc;
}

static const uint32_t POW10[10] = {1UL,      10UL,      100UL,      1000UL,      10000UL,
                                   100000UL, 1000000UL, 10000000UL, 100000000UL, 1000000000UL};

// Decimal digits of v, at least `min_digits` of them, by repeated subtraction (a 32-bit division
// costs ~600 cycles on the AVR; this is ~10x cheaper).
static uint8_t put_digits(char *out, uint32_t v, uint8_t min_digits) {
  uint8_t n = 0;
  for (int8_t i = 9; i >= 0; i--) {
    uint32_t p = POW10[i];
    char d = '0';
    while (v >= p) {
      v -= p;
      d++;
    }
    if (n || d != '0' || i < min_digits) out[n++] = d;
  }
  return n;
}

static uint8_t put_u32(char *out, uint32_t v) { return put_digits(out, v, 1); }

uint8_t sou_fmt_fixed(char *out, float v, uint8_t decimals, bool zero_unsigned) {
  uint32_t bits;
  memcpy(&bits, &v, 4);
  bool neg = (bits >> 31) != 0;
  int16_t bexp = (int16_t)((bits >> 23) & 0xFF);
  uint32_t mant = bits & 0x7FFFFFUL;
  uint32_t q;  // round(|v| * 10^decimals)
  if (bexp == 0xFF) {
    q = 0;  // not finite: never printed by the firmware (the filter never yields NaN)
  } else {
    int16_t e;
    if (bexp == 0) {
      e = -149;
    } else {
      mant |= 0x800000UL;
      e = (int16_t)(bexp - 150);
    }
    // |v| = mant * 2^e exactly; n = mant * 10^d < 2^41.
    uint64_t n = (uint64_t)mant * POW10[decimals];
    if (e >= 0) {
      q = (uint32_t)(n << e);
    } else {
      uint8_t sh = (uint8_t)(-e);
      if (sh >= 63) {
        q = 0;
      } else {
        uint64_t qq = n >> sh;
        uint64_t rem = n - (qq << sh);
        uint64_t half = (uint64_t)1 << (sh - 1);
        if (rem > half || (rem == half && (qq & 1))) qq++;
        q = (uint32_t)qq;
      }
    }
  }
  uint8_t len = 0;
  if (neg && !(zero_unsigned && q == 0)) out[len++] = '-';
  // All digits of q, at least decimals + 1, with the point before the last `decimals`.
  uint8_t nd = put_digits(out + len, q, decimals + 1);
  if (decimals) {
    for (uint8_t i = 0; i < decimals; i++) out[len + nd - i] = out[len + nd - i - 1];
    out[len + nd - decimals] = '.';
    nd++;
  }
  return len + nd;
}

static uint8_t put_str(char *out, const char *s) {
  uint8_t n = 0;
  while (s[n]) {
    out[n] = s[n];
    n++;
  }
  return n;
}

uint8_t sou_format_v1(char *out, const char *sou, const float a0[3], const float a1[3]) {
  uint8_t n = put_str(out, sou);
  for (uint8_t i = 0; i < 6; i++) {
    out[n++] = ',';
    n += sou_fmt_fixed(out + n, i < 3 ? a0[i] : a1[i - 3], 2, false);
  }
  out[n] = 0;
  return n;
}

static const char HEX[] = "0123456789ABCDEF";

uint8_t sou_format_v2(char *out, const char *sou, uint32_t seq, uint32_t t_us, uint8_t mag_flags,
                      const float *q0, const float *q1) {
  uint8_t fl = mag_flags & (SOU_F_NODE0_MAG | SOU_F_NODE1_MAG);
  if (q0) fl |= SOU_F_NODE0_PRESENT;
  if (q1) fl |= SOU_F_NODE1_PRESENT;
  uint8_t n = 0;
  out[n++] = '$';
  out[n++] = '2';
  out[n++] = ',';
  n += put_str(out + n, sou);
  out[n++] = ',';
  n += put_u32(out + n, seq);
  out[n++] = ',';
  n += put_u32(out + n, t_us);
  out[n++] = ',';
  out[n++] = HEX[fl >> 4];
  out[n++] = HEX[fl & 15];
  const float *qs[2] = {q0, q1};
  for (uint8_t k = 0; k < 2; k++) {
    for (uint8_t i = 0; i < 4; i++) {
      out[n++] = ',';
      if (qs[k]) n += sou_fmt_fixed(out + n, qs[k][i], 5, true);
    }
  }
  uint16_t crc = sou_crc16(out + 1, n - 1);
  out[n++] = '*';
  out[n++] = HEX[(crc >> 12) & 15];
  out[n++] = HEX[(crc >> 8) & 15];
  out[n++] = HEX[(crc >> 4) & 15];
  out[n++] = HEX[crc & 15];
  out[n] = 0;
  return n;
}
