// The part of the Arduino Wire (I2C master) API the sketches use, for host builds against the
// simulated board and its MPU-6050 (host_board.cpp).
#pragma once

#include "Arduino.h"

#define WIRE_HAS_TIMEOUT 1

class TwoWire {
 public:
  void begin();
  void setClock(uint32_t hz);
  void setWireTimeout(uint32_t timeout_us, bool reset_with_timeout);
  void beginTransmission(uint8_t address);
  size_t write(uint8_t b);
  uint8_t endTransmission(bool sendStop = true);
  uint8_t requestFrom(uint8_t address, uint8_t quantity, bool sendStop = true);
  int available();
  int read();
};

extern TwoWire Wire;
