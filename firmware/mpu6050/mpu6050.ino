// MPU-6050 (3-axis accelerometer + 3-axis gyro, I2C) on an Arduino Uno / Nano class board
// (ATmega328P, 16 MHz): reads all six axes at a fixed rate and streams them to imubus over the
// USB serial port.
//
// Wiring (module pin -> Arduino pin):
//
//   VCC -> 5V or 3V3  per the module: a GY-521 has its own 3.3 V regulator and takes 5 V;
//                     a bare MPU-6050 breakout without one takes 3.3 V only
//   GND -> GND
//   SDA -> A4 (SDA)
//   SCL -> A5 (SCL)
//   AD0 -> GND        I2C address 0x68 (AD0 high would make it 0x69)
//   INT -> not used
//
// The module's own pull-ups (to its 3.3 V) hold the bus; the sketch switches off the AVR's
// internal pull-ups to 5 V that Wire.begin() turns on, so the sensor's pins never see 5 V.
//
// Sensor set-up: woken from sleep on the X-gyro PLL clock, internal sample rate 1 kHz, digital
// low-pass filter chosen from RATE_HZ (below), accelerometer +-2 g (16384 counts/g), gyro
// +-250 deg/s (131 counts/(deg/s)). Each sample is one burst read of the 14 bytes from 0x3B
// (accel X/Y/Z, temperature, gyro X/Y/Z, big-endian) at 400 kHz.
//
// Output, one sample per period (see firmware/README.md for the rate / baud table):
//   OUTPUT_TEXT : "ax,ay,az,gx,gy,gz,t_us\n" as int16 counts   (imubus format csv, default map)
//   OUTPUT_FRAME: the binary frame of docs/serial-protocol.md, N = 6  (imubus format frame)
// t_us is micros() when the burst read starts (wraps at 2^32, 4 us resolution).

#include <Wire.h>

// ---- Configuration (edit the defaults here, or pass -D flags to arduino-cli) ---------------
#if !defined(OUTPUT_TEXT) && !defined(OUTPUT_FRAME)
#define OUTPUT_FRAME
#endif
#ifndef RATE_HZ
#define RATE_HZ 1000      // samples per second; the accelerometer itself updates at 1 kHz
#endif
#ifndef BAUD
#define BAUD 500000       // exact on a 16 MHz AVR: 250000, 500000, 1000000 (not 460800, 921600)
#endif
// DLPF_CFG (register 0x1A): the widest filter that still keeps the gyro's bandwidth under half
// the sample rate (1: 188 Hz, 2: 98 Hz, 3: 42 Hz, 4: 20 Hz, 5: 10 Hz, 6: 5 Hz).
#ifndef MPU_DLPF_CFG
#if RATE_HZ >= 400
#define MPU_DLPF_CFG 1
#elif RATE_HZ >= 200
#define MPU_DLPF_CFG 2
#elif RATE_HZ >= 90
#define MPU_DLPF_CFG 3
#elif RATE_HZ >= 45
#define MPU_DLPF_CFG 4
#elif RATE_HZ >= 25
#define MPU_DLPF_CFG 5
#else
#define MPU_DLPF_CFG 6
#endif
#endif
// --------------------------------------------------------------------------------------------

#if defined(OUTPUT_TEXT) && defined(OUTPUT_FRAME)
#error "define only one of OUTPUT_TEXT and OUTPUT_FRAME"
#endif
#if RATE_HZ < 1 || RATE_HZ > 2000
#error "RATE_HZ must be within 1..2000"
#endif
#if MPU_DLPF_CFG < 0 || MPU_DLPF_CFG > 6
#error "MPU_DLPF_CFG must be within 0..6"
#endif

const uint8_t CHANNELS = 6;

// Worst-case bytes per sample on the wire, for the link-capacity check below.
#ifdef OUTPUT_TEXT
#define SAMPLE_BYTES 53   // "-32768,-32768,-32768,-32768,-32768,-32768,4294967295\n"
#else
#define SAMPLE_BYTES 25   // 13 + 2 * 6
#endif
// 8N1: 10 bits on the wire per byte. A link 100 % busy leaves no slack: every write would wait.
#if (RATE_HZ * SAMPLE_BYTES * 10L) >= BAUD
#error "BAUD cannot carry RATE_HZ in this output format: raise BAUD or lower RATE_HZ (firmware/README.md)"
#endif

const uint8_t MPU_ADDR = 0x68;
const uint8_t REG_SMPLRT_DIV = 0x19;
const uint8_t REG_CONFIG = 0x1A;
const uint8_t REG_GYRO_CONFIG = 0x1B;
const uint8_t REG_ACCEL_CONFIG = 0x1C;
const uint8_t REG_ACCEL_XOUT_H = 0x3B;
const uint8_t REG_PWR_MGMT_1 = 0x6B;
const uint8_t PWR_RESET = 0x80;
const uint8_t PWR_CLK_PLL_XGYRO = 0x01;  // SLEEP bit clear: awake

const uint32_t PERIOD_US = 1000000UL / RATE_HZ;

uint32_t nextUs;     // start of the next sample slot, micros()
uint16_t seq;        // slot number: a slot without a sample (late loop, failed read) still advances it
bool sensorReady;    // configured and answering; cleared by a failed transfer

static bool writeRegister(uint8_t reg, uint8_t value) {
  Wire.beginTransmission(MPU_ADDR);
  Wire.write(reg);
  Wire.write(value);
  return Wire.endTransmission() == 0;
}

// Wakes the sensor and sets every register this sketch depends on. Also the recovery after a
// failed transfer: a sensor that lost power comes back asleep with its defaults.
static bool configureSensor() {
  return writeRegister(REG_PWR_MGMT_1, PWR_CLK_PLL_XGYRO) &&
         writeRegister(REG_SMPLRT_DIV, 0) &&          // 1 kHz / (1 + 0)
         writeRegister(REG_CONFIG, MPU_DLPF_CFG) &&
         writeRegister(REG_GYRO_CONFIG, 0x00) &&      // FS_SEL 0: +-250 deg/s
         writeRegister(REG_ACCEL_CONFIG, 0x00);       // AFS_SEL 0: +-2 g
}

// Burst-reads accel, temperature and gyro; counts = ax, ay, az, gx, gy, gz.
static bool readSensor(int16_t *counts) {
  Wire.beginTransmission(MPU_ADDR);
  Wire.write(REG_ACCEL_XOUT_H);
  if (Wire.endTransmission(false) != 0) return false;  // repeated start: keep the bus
  if (Wire.requestFrom(MPU_ADDR, (uint8_t)14) != 14) return false;
  uint8_t raw[14];
  for (uint8_t i = 0; i < 14; i++) raw[i] = (uint8_t)Wire.read();
  for (uint8_t i = 0; i < 3; i++) {
    counts[i] = (int16_t)(((uint16_t)raw[2 * i] << 8) | raw[2 * i + 1]);
    counts[3 + i] = (int16_t)(((uint16_t)raw[8 + 2 * i] << 8) | raw[8 + 2 * i + 1]);
  }
  return true;
}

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
  char line[56];
  char *p = line;
  for (uint8_t i = 0; i < n; i++) {
    int16_t v = counts[i];
    if (v < 0) *p++ = '-';
    p = putDecimal16(p, v < 0 ? (uint16_t)(-(int32_t)v) : (uint16_t)v, 0, false);
    *p++ = ',';
  }
  p = putDecimal32(p, tUs);
  *p++ = '\n';
  Serial.write((const uint8_t *)line, (size_t)(p - line));
}
#endif

void setup() {
  pinMode(LED_BUILTIN, OUTPUT);
  Serial.begin(BAUD);
  Wire.begin();
  // Wire.begin() enables the internal pull-ups to 5 V; the module's pull-ups to 3.3 V suffice.
  digitalWrite(SDA, LOW);
  digitalWrite(SCL, LOW);
  Wire.setClock(400000);
#if defined(WIRE_HAS_TIMEOUT)
  // A glitch on a loose wire can leave the TWI hardware waiting forever: give up after 3 ms.
  Wire.setWireTimeout(3000, true);
#endif
  writeRegister(REG_PWR_MGMT_1, PWR_RESET);
  delay(100);  // reset time; the sensor then sleeps until configureSensor() wakes it
  sensorReady = configureSensor();
  digitalWrite(LED_BUILTIN, sensorReady ? LOW : HIGH);
  delay(50);   // gyro start-up before the first sample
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

  // A sensor that stopped answering is reconfigured in a slot of its own (just woken, its data
  // registers are not yet fresh); meanwhile no sample goes out, the LED is lit, and seq runs
  // on, so the host counts the loss.
  if (!sensorReady) {
    sensorReady = configureSensor();
    digitalWrite(LED_BUILTIN, sensorReady ? LOW : HIGH);
    seq++;
    return;
  }
  int16_t counts[CHANNELS];
  uint32_t tUs = micros();
  if (!readSensor(counts)) {
    sensorReady = false;
    digitalWrite(LED_BUILTIN, HIGH);
  } else {
#ifdef OUTPUT_FRAME
    sendFrame(seq, tUs, counts, CHANNELS);
#else
    sendLine(tUs, counts, CHANNELS);
#endif
  }
  seq++;
}
