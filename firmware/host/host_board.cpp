// A simulated Uno-class board for running a sketch as a host program: a virtual clock that each
// API call advances by roughly what it costs on a 16 MHz ATmega328P, analogue inputs and an
// MPU-6050 on I2C that produce known patterns, a 64-byte serial transmit buffer drained at the
// baud rate. Serial output goes to stdout as raw bytes; every sensor value handed to the sketch
// and every configuration call goes to stderr as one line, so a test can compare the two.
//
// Usage: <program> [key=value ...]
//   run_us=N        simulated time to run loop() after setup(), us (default 100000)
//   start_us=N      micros() at power-up, to exercise the 2^32 wrap (default 0)
//   stall_at_us=T   the first sensor access at or after T us (since power-up) takes ...
//   stall_us=D      ... D us longer (default 0: no stall)
//   nack_from_us=T  the MPU-6050 stops answering at T us ...
//   nack_for_us=D   ... for D us, then returns power-cycled: asleep, registers at defaults
//   mpu_absent=1    no device on the I2C bus at all

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "Arduino.h"
#include "Wire.h"

HardwareSerial Serial;
TwoWire Wire;

namespace {

// Costs on a 16 MHz ATmega328P, ns.
const uint64_t MICROS_NS = 3000;       // one micros() call
const uint64_t LOOP_NS = 1000;         // loop() entry and exit
const uint64_t ANALOG_READ_NS = 112000;  // 13 ADC clocks at 125 kHz plus the call
const uint64_t SERIAL_BYTE_NS = 1500;  // Serial.write() of one byte into the buffer
const uint64_t TX_BUFFER = 64;         // SERIAL_TX_BUFFER_SIZE of the AVR core

uint64_t now_ns = 0;
uint64_t start_us = 0;
uint64_t run_us = 100000;
uint64_t stall_at_ns = 0, stall_ns = 0;
bool stall_done = false;
uint64_t nack_from_ns = 0, nack_for_ns = 0;
bool mpu_absent = false;

int analog_mode = DEFAULT;
unsigned long analog_reads[32];

unsigned long baud = 0;
uint64_t tx_busy_until_ns = 0;  // when the last queued byte has left the wire
uint64_t tx_bytes = 0;
uint64_t max_block_ns = 0;

bool wire_begun = false;
uint32_t wire_hz = 100000;

void advance(uint64_t ns) { now_ns += ns; }

// A one-off delay on the first sensor access after stall_at_us: a long interrupt or a slow read.
void maybe_stall() {
  if (stall_ns && !stall_done && now_ns >= stall_at_ns) {
    stall_done = true;
    advance(stall_ns);
  }
}

// --- MPU-6050 register model ----------------------------------------------------------------
const uint8_t MPU_ADDR = 0x68;
uint8_t regs[128];
uint8_t reg_ptr = 0;
unsigned long mpu_samples = 0;
bool mpu_was_gone = false;

void mpu_power_on() {
  memset(regs, 0, sizeof regs);
  regs[0x6B] = 0x40;  // PWR_MGMT_1 after power-up: SLEEP
  regs[0x75] = 0x68;  // WHO_AM_I
}

bool mpu_answers() {
  if (mpu_absent) return false;
  bool gone = nack_for_ns && now_ns >= nack_from_ns && now_ns < nack_from_ns + nack_for_ns;
  if (gone) {
    mpu_was_gone = true;
  } else if (mpu_was_gone) {
    mpu_was_gone = false;
    mpu_power_on();
    fprintf(stderr, "mpu_power_cycled\n");
  }
  return !gone;
}

// A fresh sample in the data registers 0x3B..0x48, covering the whole int16 range over time.
void mpu_update_data() {
  if (regs[0x6B] & 0x40) {
    fprintf(stderr, "mpu_stale_read\n");
    return;
  }
  unsigned long k = mpu_samples++;
  int16_t w[7];
  for (int i = 0; i < 7; i++) w[i] = (int16_t)(((k * 7919UL + i * 4099UL) & 0xFFFF) - 32768L);
  for (int i = 0; i < 7; i++) {
    regs[0x3B + 2 * i] = (uint8_t)((uint16_t)w[i] >> 8);
    regs[0x3B + 2 * i + 1] = (uint8_t)w[i];
  }
  fprintf(stderr, "mpu_sample %lu %d %d %d %d %d %d\n", k, w[0], w[1], w[2], w[4], w[5], w[6]);
}

void mpu_write(uint8_t reg, uint8_t value) {
  fprintf(stderr, "i2c_write %02x %02x\n", reg, value);
  if (reg == 0x6B && (value & 0x80)) {
    mpu_power_on();
    return;
  }
  regs[reg & 0x7F] = value;
}

uint64_t i2c_bytes_ns(unsigned n) { return (uint64_t)(9 * n + 2) * 1000000000ULL / wire_hz; }

uint8_t wire_addr = 0;
uint8_t wire_tx[32];
unsigned wire_tx_len = 0;
uint8_t wire_rx[32];
unsigned wire_rx_len = 0, wire_rx_pos = 0;

}  // namespace

// --- Arduino API --------------------------------------------------------------------------------
void pinMode(uint8_t, uint8_t) {}
void digitalWrite(uint8_t pin, uint8_t value) {
  advance(3000);
  fprintf(stderr, "digital_write %u %u\n", pin, value);
}
int digitalRead(uint8_t) { return LOW; }

void analogReference(uint8_t mode) {
  analog_mode = mode;
  fprintf(stderr, "analog_reference %u\n", mode);
}

int analogRead(uint8_t pin) {
  if (analog_mode != EXTERNAL)
    fprintf(stderr, "error analogRead on reference %d while AREF is driven\n", analog_mode);
  maybe_stall();
  unsigned ch = pin >= A0 ? pin - A0 : pin;
  unsigned long n = analog_reads[ch & 31]++;
  int value = (int)((ch * 211UL + n * 97UL) % 1024);
  advance(ANALOG_READ_NS);
  fprintf(stderr, "analog_read %u %d\n", ch, value);
  return value;
}

unsigned long micros() {
  advance(MICROS_NS);
  uint64_t us = (start_us + now_ns / 1000) & 0xFFFFFFFFULL;
  return (unsigned long)(us & ~3ULL);  // Timer0 ticks every 4 us
}
unsigned long millis() { return (unsigned long)(((start_us + now_ns / 1000) / 1000) & 0xFFFFFFFFULL); }
void delay(unsigned long ms) { advance((uint64_t)ms * 1000000ULL); }
void delayMicroseconds(unsigned int us) { advance((uint64_t)us * 1000ULL); }

void HardwareSerial::begin(unsigned long b) {
  baud = b;
  fprintf(stderr, "serial_begin %lu\n", b);
}

size_t HardwareSerial::write(uint8_t b) {
  if (!baud) {
    fprintf(stderr, "error Serial.write before Serial.begin\n");
    return 0;
  }
  const uint64_t byte_ns = 10ULL * 1000000000ULL / baud;  // 8N1
  if (tx_busy_until_ns < now_ns) tx_busy_until_ns = now_ns;
  // Buffer full: write() waits until the oldest byte has gone out, as the AVR core does.
  uint64_t queued_ns = tx_busy_until_ns - now_ns;
  if (queued_ns > TX_BUFFER * byte_ns) {
    uint64_t wait = queued_ns - TX_BUFFER * byte_ns;
    if (wait > max_block_ns) max_block_ns = wait;
    advance(wait);
  }
  tx_busy_until_ns += byte_ns;
  advance(SERIAL_BYTE_NS);
  fputc(b, stdout);
  tx_bytes++;
  return 1;
}

size_t HardwareSerial::write(const uint8_t *buf, size_t n) {
  for (size_t i = 0; i < n; i++) write(buf[i]);
  return n;
}

int HardwareSerial::availableForWrite() {
  if (!baud) return 0;
  const uint64_t byte_ns = 10ULL * 1000000000ULL / baud;
  uint64_t queued = tx_busy_until_ns > now_ns ? (tx_busy_until_ns - now_ns) / byte_ns : 0;
  return queued >= TX_BUFFER ? 0 : (int)(TX_BUFFER - queued);
}

void HardwareSerial::flush() {
  if (tx_busy_until_ns > now_ns) now_ns = tx_busy_until_ns;
}

void TwoWire::begin() {
  wire_begun = true;
  fprintf(stderr, "wire_begin\n");
}
void TwoWire::setClock(uint32_t hz) {
  wire_hz = hz;
  fprintf(stderr, "wire_clock %u\n", hz);
}
void TwoWire::setWireTimeout(uint32_t timeout_us, bool reset) {
  fprintf(stderr, "wire_timeout %u %d\n", timeout_us, reset ? 1 : 0);
}
void TwoWire::beginTransmission(uint8_t address) {
  wire_addr = address;
  wire_tx_len = 0;
}
size_t TwoWire::write(uint8_t b) {
  if (wire_tx_len >= sizeof wire_tx) return 0;
  wire_tx[wire_tx_len++] = b;
  return 1;
}

uint8_t TwoWire::endTransmission(bool) {
  if (!wire_begun) fprintf(stderr, "error Wire used before Wire.begin\n");
  maybe_stall();
  if (wire_addr != MPU_ADDR || !mpu_answers()) {
    advance(i2c_bytes_ns(1));
    return 2;  // address NACK
  }
  advance(i2c_bytes_ns(1 + wire_tx_len));
  if (wire_tx_len >= 1) {
    reg_ptr = wire_tx[0];
    for (unsigned i = 1; i < wire_tx_len; i++) mpu_write((uint8_t)(reg_ptr++), wire_tx[i]);
  }
  return 0;
}

uint8_t TwoWire::requestFrom(uint8_t address, uint8_t quantity, bool) {
  if (!wire_begun) fprintf(stderr, "error Wire used before Wire.begin\n");
  wire_rx_len = wire_rx_pos = 0;
  if (address != MPU_ADDR || !mpu_answers()) {
    advance(i2c_bytes_ns(1));
    return 0;
  }
  if (reg_ptr == 0x3B && quantity == 14) mpu_update_data();
  for (unsigned i = 0; i < quantity && i < sizeof wire_rx; i++) wire_rx[wire_rx_len++] = regs[(reg_ptr++) & 0x7F];
  advance(i2c_bytes_ns(1 + quantity));
  return (uint8_t)wire_rx_len;
}

int TwoWire::available() { return (int)(wire_rx_len - wire_rx_pos); }
int TwoWire::read() { return wire_rx_pos < wire_rx_len ? wire_rx[wire_rx_pos++] : -1; }

// --- the board's main -------------------------------------------------------------------------
static uint64_t arg(int argc, char **argv, const char *key, uint64_t fallback) {
  size_t n = strlen(key);
  for (int i = 1; i < argc; i++)
    if (!strncmp(argv[i], key, n) && argv[i][n] == '=') return strtoull(argv[i] + n + 1, 0, 10);
  return fallback;
}

int main(int argc, char **argv) {
  run_us = arg(argc, argv, "run_us", run_us);
  start_us = arg(argc, argv, "start_us", 0);
  stall_at_ns = arg(argc, argv, "stall_at_us", 0) * 1000;
  stall_ns = arg(argc, argv, "stall_us", 0) * 1000;
  nack_from_ns = arg(argc, argv, "nack_from_us", 0) * 1000;
  nack_for_ns = arg(argc, argv, "nack_for_us", 0) * 1000;
  mpu_absent = arg(argc, argv, "mpu_absent", 0) != 0;
  mpu_power_on();

  setup();
  uint64_t end_ns = now_ns + run_us * 1000;
  fprintf(stderr, "setup_end_us %llu\n", (unsigned long long)(now_ns / 1000));
  while (now_ns < end_ns) {
    loop();
    advance(LOOP_NS);
  }
  fflush(stdout);
  fprintf(stderr, "tx_bytes %llu\n", (unsigned long long)tx_bytes);
  fprintf(stderr, "max_write_block_us %llu\n", (unsigned long long)(max_block_ns / 1000));
  fprintf(stderr, "mpu_regs 19=%02x 1a=%02x 1b=%02x 1c=%02x 6b=%02x\n", regs[0x19], regs[0x1A], regs[0x1B],
          regs[0x1C], regs[0x6B]);
  return 0;
}
