// An ATmega328P at 16 MHz in simavr running a sketch's real ELF build: analogue inputs on ADC0..7
// with AREF at 3.3 V, an MPU-6050 on the TWI bus at 0x68, and UART0 captured. The serial bytes
// go to a file; each sensor value handed to the sketch and the cycle counts of ADC conversions
// and I2C transfers go to stderr, one line each, so a test can compare and time them.
//
// Usage: avr_board FIRMWARE.elf RUN_MS OUTPUT_FILE   (simulates RUN_MS ms; writes the serial bytes)
// Build: cc avr_board.c -I/usr/include/simavr -lsimavr -o avr_board

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_adc.h"
#include "avr_twi.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"

static avr_t *avr;

// --- UART0: every byte the sketch writes to UDR0 ---------------------------------------------
static unsigned char *uart_buf;
static size_t uart_len, uart_cap;
static avr_cycle_count_t uart_last_cycle, uart_min_gap = ~(avr_cycle_count_t)0;

static void uart_out(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  if (uart_len == uart_cap) {
    uart_cap = uart_cap ? 2 * uart_cap : 65536;
    uart_buf = realloc(uart_buf, uart_cap);
  }
  // The shortest spacing between two bytes is the UART's byte time, set by UBRR0.
  if (uart_len && avr->cycle - uart_last_cycle < uart_min_gap) uart_min_gap = avr->cycle - uart_last_cycle;
  uart_last_cycle = avr->cycle;
  uart_buf[uart_len++] = (unsigned char)value;
}

// --- ADC: a new known value on the selected channel at the start of every conversion ----------
static avr_irq_t *adc_irq;
static unsigned long adc_reads[16];
static const uint32_t AREF_MV = 3300;

static void adc_trigger(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  union {
    avr_adc_mux_t mux;
    uint32_t v;
  } e = {.v = value};
  unsigned ch = e.mux.src & 15;
  unsigned long n = adc_reads[ch]++;
  unsigned count = (unsigned)((ch * 211UL + n * 97UL) % 1024);
  // The smallest whole millivolt that converts to `count` (simavr truncates mV * 1023 / AREF).
  uint32_t mv = (count * AREF_MV + 1022) / 1023;
  avr_raise_irq(adc_irq + ADC_IRQ_ADC0 + ch, mv);
  fprintf(stderr, "adc %u %u %llu\n", ch, count, (unsigned long long)avr->cycle);
}

// --- MPU-6050 on TWI ------------------------------------------------------------------------------
static avr_irq_t *twi_irq;      // our side: [TWI_IRQ_INPUT] to the AVR, [TWI_IRQ_OUTPUT] from it
static const uint8_t MPU_ADDR8 = 0x68 << 1;
static uint8_t regs[128];
static uint8_t reg_ptr;
static int selected, first_write;
static unsigned long mpu_samples;

static void mpu_power_on(void) {
  memset(regs, 0, sizeof regs);
  regs[0x6B] = 0x40;
  regs[0x75] = 0x68;
}

static void mpu_update_data(void) {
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

static void twi_reply(uint8_t msg, uint8_t addr, uint8_t data) {
  avr_raise_irq(twi_irq + TWI_IRQ_INPUT, avr_twi_irq_msg(msg, addr, data));
}

static void twi_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  avr_twi_msg_irq_t v;
  v.u.v = value;
  if (v.u.twi.msg & TWI_COND_STOP) {
    if (selected) fprintf(stderr, "i2c_stop %llu\n", (unsigned long long)avr->cycle);
    selected = 0;
  }
  if (v.u.twi.msg & TWI_COND_START) {
    selected = 0;
    if ((v.u.twi.addr & 0xFE) == MPU_ADDR8) {
      selected = v.u.twi.addr;
      first_write = 1;
      fprintf(stderr, "i2c_start %c %llu\n", (v.u.twi.addr & 1) ? 'r' : 'w',
              (unsigned long long)avr->cycle);
      if ((v.u.twi.addr & 1) && reg_ptr == 0x3B) mpu_update_data();
      twi_reply(TWI_COND_ACK, selected, 1);
    }
  }
  if (!selected) return;
  if (v.u.twi.msg & TWI_COND_WRITE) {
    twi_reply(TWI_COND_ACK, selected, 1);
    if (first_write) {
      reg_ptr = v.u.twi.data & 0x7F;
      first_write = 0;
    } else {
      fprintf(stderr, "i2c_write %02x %02x\n", reg_ptr, v.u.twi.data);
      if (reg_ptr == 0x6B && (v.u.twi.data & 0x80))
        mpu_power_on();
      else
        regs[reg_ptr] = v.u.twi.data;
      reg_ptr = (reg_ptr + 1) & 0x7F;
    }
  }
  if (v.u.twi.msg & TWI_COND_READ) {
    twi_reply(TWI_COND_READ, selected, regs[reg_ptr]);
    reg_ptr = (reg_ptr + 1) & 0x7F;
  }
}

int main(int argc, char **argv) {
  if (argc < 4) {
    fprintf(stderr, "usage: %s FIRMWARE.elf RUN_MS OUTPUT_FILE\n", argv[0]);
    return 2;
  }
  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  if (elf_read_firmware(argv[1], &fw)) {
    fprintf(stderr, "error cannot read %s\n", argv[1]);
    return 2;
  }
  avr = avr_make_mcu_by_name("atmega328p");
  if (!avr) return 2;
  avr_init(avr);
  avr_load_firmware(avr, &fw);
  avr->frequency = 16000000;
  avr->vcc = avr->avcc = 5000;
  avr->aref = AREF_MV;
  avr->log = 0;

  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~AVR_UART_FLAG_STDIO;
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);

  adc_irq = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, 0);
  avr_irq_register_notify(adc_irq + ADC_IRQ_OUT_TRIGGER, adc_trigger, NULL);

  static const char *twi_names[2] = {"8>mpu.in", "8<mpu.out"};
  twi_irq = avr_alloc_irq(&avr->irq_pool, 0, 2, twi_names);
  avr_irq_register_notify(twi_irq + TWI_IRQ_OUTPUT, twi_hook, NULL);
  avr_connect_irq(twi_irq + TWI_IRQ_INPUT, avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT));
  avr_connect_irq(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), twi_irq + TWI_IRQ_OUTPUT);
  mpu_power_on();

  avr_cycle_count_t end = (avr_cycle_count_t)atol(argv[2]) * 16000;
  int state = cpu_Running;
  while (avr->cycle < end && state != cpu_Done && state != cpu_Crashed) state = avr_run(avr);

  FILE *out = fopen(argv[3], "wb");
  if (!out || fwrite(uart_buf, 1, uart_len, out) != uart_len || fclose(out)) {
    fprintf(stderr, "error cannot write %s\n", argv[3]);
    return 2;
  }
  fprintf(stderr, "uart_bytes %zu\n", uart_len);
  fprintf(stderr, "uart_min_gap_cycles %llu\n", (unsigned long long)uart_min_gap);
  fprintf(stderr, "end_cycle %llu state %d\n", (unsigned long long)avr->cycle, state);
  fprintf(stderr, "mpu_regs 19=%02x 1a=%02x 1b=%02x 1c=%02x 6b=%02x\n", regs[0x19], regs[0x1A], regs[0x1B],
          regs[0x1C], regs[0x6B]);
  return state == cpu_Crashed ? 1 : 0;
}
