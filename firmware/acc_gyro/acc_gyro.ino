// Acc_Gyro board (LIS331AL accelerometer + LPR550AL 2-axis gyro, analogue outputs) on an
// Arduino Uno / Nano class board (ATmega328P, 16 MHz): samples the five analogue channels at a
// fixed rate and streams them to imubus over the USB serial port.
//
// Wiring (Acc_Gyro board pin -> Arduino pin):
//
//   3.3V  -> 3V3      the board runs from 3.3 V (both sensors are 3.3 V parts)
//   GND   -> GND
//   AX    -> A0       LIS331AL X output   -> AdcRx
//   AY    -> A1       LIS331AL Y output   -> AdcRy
//   AZ    -> A2       LIS331AL Z output   -> AdcRz
//   GX4   -> A3       LPR550AL X output, 4x amplified (2 mV/deg/s, +-500 deg/s) -> AdcGyroXZ
//   GY4   -> A4       LPR550AL Y output, 4x amplified (2 mV/deg/s, +-500 deg/s) -> AdcGyroYZ
//   jumper 3V3 -> AREF
//
// The ADC reference is the same 3.3 V rail that powers the sensors (Vref = 3.3 V, 10-bit ADC),
// so the ratiometric outputs read the same counts whatever the exact rail voltage is. The sketch
// selects analogReference(EXTERNAL) before its first analogRead(): with AREF wired to 3.3 V, a
// conversion on the DEFAULT (AVCC) reference would short the internal reference against it.
// The 1x gyro outputs (GX, GY) stay unconnected. On a Nano clone with a CH340 the 3V3 pin
// supplies little current: use a 3.3 V regulator there and feed AREF from it.
//
// Output, one sample per period (see firmware/README.md for the rate / baud table):
//   OUTPUT_TEXT : "AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ,t_us\n"     (imubus format acc_gyro)
//   OUTPUT_FRAME: the binary frame of docs/serial-protocol.md, N = 5  (imubus format frame)
// t_us is micros() when the sample's first conversion starts (wraps at 2^32, 4 us resolution);
// the five conversions follow each other about 107 us apart.

// ---- Configuration (edit the defaults here, or pass -D flags to arduino-cli) ---------------
#if !defined(OUTPUT_TEXT) && !defined(OUTPUT_FRAME)
#define OUTPUT_FRAME
#endif
#ifndef RATE_HZ
#define RATE_HZ 1000      // samples per second; 1000 is the ceiling at the default ADC clock
#endif
#ifndef BAUD
#define BAUD 500000       // exact on a 16 MHz AVR: 250000, 500000, 1000000 (not 460800, 921600)
#endif
// --------------------------------------------------------------------------------------------

#if defined(OUTPUT_TEXT) && defined(OUTPUT_FRAME)
#error "define only one of OUTPUT_TEXT and OUTPUT_FRAME"
#endif
#if RATE_HZ < 1 || RATE_HZ > 2000
#error "RATE_HZ must be within 1..2000"
#endif

const uint8_t CHANNELS = 5;
const uint8_t PINS[CHANNELS] = {A0, A1, A2, A3, A4};

// Worst-case bytes per sample on the wire, for the link-capacity check below.
#ifdef OUTPUT_TEXT
#define SAMPLE_BYTES 36   // "1023,1023,1023,1023,1023,4294967295\n"
#else
#define SAMPLE_BYTES 23   // 13 + 2 * 5
#endif
// 8N1: 10 bits on the wire per byte. A link 100 % busy leaves no slack: every write would wait.
#if (RATE_HZ * SAMPLE_BYTES * 10L) >= BAUD
#error "BAUD cannot carry RATE_HZ in this output format: raise BAUD or lower RATE_HZ (firmware/README.md)"
#endif

const uint32_t PERIOD_US = 1000000UL / RATE_HZ;

uint32_t nextUs;  // start of the next sample slot, micros()
uint16_t seq;     // slot number: a slot skipped because the loop fell behind still advances it

#ifdef OUTPUT_FRAME
// CRC-16/CCITT-FALSE: poly 0x1021, MSB first, init 0xFFFF (set by the caller). On the AVR,
// avr-libc's assembly version of this polynomial; elsewhere the same in C.
#if defined(__AVR__)
#include <util/crc16.h>
#define crc16Update _crc_xmodem_update
#else
static uint16_t crc16Update(uint16_t crc, uint8_t b) {
  uint8_t x = (uint8_t)(crc >> 8) ^ b;
  x ^= x >> 4;
  return (uint16_t)((crc << 8) ^ ((uint16_t)x << 12) ^ ((uint16_t)x << 5) ^ x);
}
#endif

static uint8_t *put16(uint8_t *p, uint16_t v) {
  *p++ = (uint8_t)v;
  *p++ = (uint8_t)(v >> 8);
  return p;
}

// Sends one frame: sync, L, version 1, seq, time, N, counts, CRC over L..counts; little-endian.
static void sendFrame(uint16_t frameSeq, uint32_t tUs, const int16_t *counts, uint8_t n) {
  uint8_t buf[13 + 2 * 8];
  uint8_t *p = buf;
  *p++ = 0xA5;
  *p++ = 0x5A;
  *p++ = (uint8_t)(8 + 2 * n);
  *p++ = 1;
  p = put16(p, frameSeq);
  p = put16(p, (uint16_t)tUs);
  p = put16(p, (uint16_t)(tUs >> 16));
  *p++ = n;
  for (uint8_t i = 0; i < n; i++) p = put16(p, (uint16_t)counts[i]);
  uint16_t crc = 0xFFFF;
  for (uint8_t *q = buf + 2; q < p; q++) crc = crc16Update(crc, *q);
  p = put16(p, crc);
  Serial.write(buf, (size_t)(p - buf));
}
#else
// Decimal digits of v < 100000 from place `first` on (0: ten-thousands, 4: units), leading zeros
// dropped unless `keep`. Subtracting powers of ten instead of dividing: the AVR has no divider,
// and Print's division per digit makes a worst-case line 0.6 ms slower, too slow for 1 kHz.
static char *putDecimal16(char *p, uint16_t v, uint8_t first, bool keep) {
  static const uint16_t POW10[5] = {10000, 1000, 100, 10, 1};
  for (uint8_t i = first; i < 5; i++) {
    char d = '0';
    while (v >= POW10[i]) {
      v -= POW10[i];
      d++;
    }
    if (d != '0' || keep || i == 4) {
      *p++ = d;
      keep = true;
    }
  }
  return p;
}

// Decimal digits of a u32: 32-bit steps only down to the ten-thousands, the rest in 16 bits.
static char *putDecimal32(char *p, uint32_t v) {
  static const uint32_t POW10[6] = {1000000000UL, 100000000UL, 10000000UL, 1000000UL, 100000UL, 10000UL};
  bool started = false;
  for (uint8_t i = 0; i < 6; i++) {
    char d = '0';
    while (v >= POW10[i]) {
      v -= POW10[i];
      d++;
    }
    if (d != '0' || started) {
      *p++ = d;
      started = true;
    }
  }
  return putDecimal16(p, (uint16_t)v, 1, started);  // v < 10000 now
}

static void sendLine(uint32_t tUs, const int16_t *counts, uint8_t n) {
  char line[40];
  char *p = line;
  for (uint8_t i = 0; i < n; i++) {
    p = putDecimal16(p, (uint16_t)counts[i], 1, false);  // ADC counts are 0..1023
    *p++ = ',';
  }
  p = putDecimal32(p, tUs);
  *p++ = '\n';
  Serial.write((const uint8_t *)line, (size_t)(p - line));
}
#endif

void setup() {
  analogReference(EXTERNAL);  // before any analogRead(): AREF is wired to 3.3 V
  // The first conversion after a reference change is not accurate: throw a few away.
  for (uint8_t i = 0; i < 4; i++) analogRead(PINS[0]);
  Serial.begin(BAUD);
  nextUs = micros();
  seq = 0;
}

void loop() {
  uint32_t now = micros();
  if ((int32_t)(now - nextUs) < 0) return;
  // Behind by whole periods (a long interrupt, a blocked write): skip those slots rather than
  // sending a burst, and count them in seq so the host sees the gap.
  uint32_t late = now - nextUs;
  if (late >= PERIOD_US) {
    uint32_t missed = late / PERIOD_US;
    nextUs += missed * PERIOD_US;
    seq += (uint16_t)missed;
  }
  nextUs += PERIOD_US;

  uint32_t tUs = micros();
  int16_t counts[CHANNELS];
  for (uint8_t i = 0; i < CHANNELS; i++) counts[i] = (int16_t)analogRead(PINS[i]);
#ifdef OUTPUT_FRAME
  sendFrame(seq, tUs, counts, CHANNELS);
#else
  sendLine(tUs, counts, CHANNELS);
#endif
  seq++;
}
