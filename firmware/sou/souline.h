// The SOU's serial lines (docs/wire.md section 1), byte for byte as crates/mocap-wire's
// format_v1/format_v2 print them. Plain C++ (no Arduino headers, no printf): used by the sketch and,
// on the host, by the tests that compare it with the Rust reference.
#ifndef SOU_SOULINE_H
#define SOU_SOULINE_H

#include <stddef.h>
#include <stdint.h>

// Longest line: "$2," + 16-char id + 2 x 10-digit u32 + flags + 8 x "-0.70711" + "*XXXX" = 121.
#define SOU_LINE_MAX 128

// v2 flag bits (mocap_wire::line::flags).
#define SOU_F_NODE0_PRESENT 0x01
#define SOU_F_NODE1_PRESENT 0x02
#define SOU_F_NODE0_MAG 0x04
#define SOU_F_NODE1_MAG 0x08

// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor).
uint16_t sou_crc16(const char *data, size_t len);

// Writes v with exactly `decimals` (<= 5) fraction digits, correctly rounded from the float's exact
// value, ties to even (as Rust's `{:.N}`); a negative value keeps its '-' even when it rounds to
// zero, unless `zero_unsigned` (then such a value prints as 0.000…). Returns the number of chars
// written (no NUL). |v| must be < 2^24 / 10^decimals.
uint8_t sou_fmt_fixed(char *out, float v, uint8_t decimals, bool zero_unsigned);

// The thesis's line: "<sou>,<yaw1>,<pitch1>,<roll1>,<yaw2>,<pitch2>,<roll2>", two decimals, no
// line ending. a0/a1 = {yaw, pitch, roll} (getYaw() convention). NUL-terminated; returns length.
uint8_t sou_format_v1(char *out, const char *sou, const float a0[3], const float a1[3]);

// Our line: "$2,<sou>,<seq>,<t_us>,<flags>,<q0 x4>,<q1 x4>*<CRC>". q0/q1 = {w,x,y,z} or 0 when the
// sensor is missing (empty fields, present bit clear). mag_flags: only SOU_F_NODE*_MAG are used.
uint8_t sou_format_v2(char *out, const char *sou, uint32_t seq, uint32_t t_us, uint8_t mag_flags,
                      const float *q0, const float *q1);

#endif
