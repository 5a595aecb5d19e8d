// The part of the Arduino API the sketches use, for building them as host programs against a
// simulated board (host_board.cpp). Constants match the ATmega328P core.
#pragma once

#include <stddef.h>
#include <stdint.h>
#include <string.h>

typedef uint8_t byte;
typedef bool boolean;

#define HIGH 1
#define LOW 0
#define INPUT 0x0
#define OUTPUT 0x1
#define INPUT_PULLUP 0x2

// analogReference() modes of the ATmega328P core.
#define EXTERNAL 0
#define DEFAULT 1
#define INTERNAL 3

static const uint8_t A0 = 14, A1 = 15, A2 = 16, A3 = 17, A4 = 18, A5 = 19, A6 = 20, A7 = 21;
static const uint8_t SDA = 18, SCL = 19;
static const uint8_t LED_BUILTIN = 13;

void pinMode(uint8_t pin, uint8_t mode);
void digitalWrite(uint8_t pin, uint8_t value);
int digitalRead(uint8_t pin);
int analogRead(uint8_t pin);
void analogReference(uint8_t mode);
unsigned long micros();
unsigned long millis();
void delay(unsigned long ms);
void delayMicroseconds(unsigned int us);

class HardwareSerial {
 public:
  void begin(unsigned long baud);
  void end() {}
  size_t write(uint8_t b);
  size_t write(const uint8_t *buf, size_t n);
  size_t write(const char *s) { return write((const uint8_t *)s, strlen(s)); }
  size_t print(const char *s) { return write(s); }
  int availableForWrite();
  void flush();
  operator bool() { return true; }
};

extern HardwareSerial Serial;

void setup();
void loop();
