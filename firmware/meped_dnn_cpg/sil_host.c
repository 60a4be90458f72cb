/* Software-in-the-loop host of the DNN-CPG firmware: the whole sketch (the ELF `make` builds for the Mega)
 * in simavr (ATmega2560, 16 MHz), its USART0 connected to this program's stdin / stdout. Built and driven
 * by meped_rl/bridge/sil.py (SketchSim); not part of the firmware.
 *
 *   sil_host <elf> <loop addr> <ram addr> <ram bytes> <probe addr>...
 *
 * Addresses are byte addresses (avr-nm): the entry of loop(), a window of the data space to read back after
 * each run and at the end of every iteration that ran a step (the sketch's motion_t), and up to 8 probes
 * (function entries: dnn_cpg_set_command, dnn_cpg_step, ...; the second marks a step iteration). Requests on
 * stdin, little endian:
 *   'R' <u64 until_cycle> <u16 echo_us> <u32 n> <n bytes>: queue the bytes for the AVR's receive line (one every
 *       byte time at the sketch's baud rate, after those queued before), run the AVR until its cycle counter
 *       reaches until_cycle, then reply; echo_us: the HC-SR04's echo for the triggers in this run (0xFFFF: no
 *       echo, the sensor's 38 ms pulse);
 *   'Q': quit.
 * Reply on stdout (simavr's own messages go to stderr):
 *   'O' <u64 cycle> <u8 cpu state>
 *   <u32 n> n x (<u8 byte> <u64 cycle>): what the sketch sent, each byte with the cycle its transmission began
 *   <u32 n> n x <u64 cycle>: the cycles at which the queued bytes were put on the receive line in this run
 *   <u32 n> n x (<u64 start> <u64 end> <u64 probe cycle> x probes <u16 OCR x 8> <ram bytes>): the loop()
 *       iterations that ran a step (entry of loop() to the next entry; the cycle each probe was first entered
 *       in it, 0: not; the pulse widths and the data-space window at its end)
 *   <u32 count> <u64 longest>: the other loop() iterations, their number and longest duration in cycles
 *   <u16 x 8>: OCR3A, OCR3B, OCR3C, OCR4A, OCR4B, OCR4C, OCR5A, OCR5B (the servo pulse widths, 0.5 us)
 *   <ram bytes>: the data-space window.
 * Interrupts run within the iteration they interrupt: an iteration's cycles are the whole sketch's.
 * The HC-SR04 (the sketch's trigger PB6, echo PB5): 250 us after a trigger pulse ends the echo pin rises, and
 * falls echo_us later. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>

#define F_CPU 16000000UL
#define BAUD 115200UL
#define BYTE_CYCLES ((F_CPU * 10UL + BAUD / 2) / BAUD) /* start bit, 8 data bits, stop bit */
#define MAX_QUEUE 65536
#define MAX_EVENTS 65536

static const uint16_t OCR_ADDR[8] = {0x98, 0x9A, 0x9C, 0xA8, 0xAA, 0xAC, 0x128, 0x12A};

static avr_t *avr;
static avr_irq_t *uart_in;
static int xon = 1;
static uint8_t queue[MAX_QUEUE];
static uint32_t q_head, q_tail;
static avr_cycle_count_t next_inject;

static uint8_t out_bytes[MAX_EVENTS];
static avr_cycle_count_t out_cycles[MAX_EVENTS], in_cycles[MAX_EVENTS];
static uint32_t n_out, n_in;

#define MAX_PROBES 8
#define MAX_RAM 512
typedef struct {
    uint64_t start, end, probe[MAX_PROBES];
    uint16_t ocr[8];
    uint8_t ram[MAX_RAM];
} iteration_t;
static iteration_t iters[4096];
static uint32_t n_iters, n_other, n_probes, probe_pc[MAX_PROBES], ram_addr, ram_len;
static uint64_t other_max;
static iteration_t cur;
static int have_cur;

static void on_output(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    if (n_out < MAX_EVENTS) {
        out_bytes[n_out] = (uint8_t)value;
        out_cycles[n_out++] = avr->cycle;
    }
}
static void on_xon(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq, (void)value, (void)param;
    xon = 1;
}
static void on_xoff(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq, (void)value, (void)param;
    xon = 0;
}

/* The HC-SR04: the echo of the triggers in the current run, the echo pin, the trigger pin's last level. */
#define ECHO_DELAY_CYCLES (F_CPU / 1000000UL * 250UL)
#define NO_ECHO_US 38000UL
static uint16_t echo_us = 0xFFFF;
static avr_irq_t *echo_pin;
static uint32_t trig_level;

static avr_cycle_count_t echo_fall(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a, (void)when, (void)param;
    avr_raise_irq(echo_pin, 0);
    return 0;
}
static avr_cycle_count_t echo_rise(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)when;
    avr_raise_irq(echo_pin, 1);
    avr_cycle_timer_register(a, (avr_cycle_count_t)(uintptr_t)param * (F_CPU / 1000000UL), echo_fall, NULL);
    return 0;
}
static void on_trigger(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq, (void)param;
    if (trig_level && !value) { /* the trigger pulse ended */
        uintptr_t us = echo_us == 0xFFFF ? NO_ECHO_US : echo_us;
        avr_cycle_timer_register(avr, ECHO_DELAY_CYCLES, echo_rise, (void *)us);
    }
    trig_level = value;
}

static void read_exact(void *dst, size_t n) {
    if (fread(dst, 1, n, stdin) != n) {
        exit(0); /* the driver went away */
    }
}

static FILE *proto; /* the replies: the process's stdout; simavr's own messages go to stderr */
static void put(const void *src, size_t n) { fwrite(src, 1, n, proto); }

static void read_ocr(uint16_t *ocr) {
    for (int k = 0; k < 8; ++k) {
        ocr[k] = (uint16_t)(avr->data[OCR_ADDR[k]] | (avr->data[OCR_ADDR[k] + 1] << 8));
    }
}

static void close_iteration(avr_cycle_count_t now) {
    if (!have_cur) {
        return;
    }
    cur.end = now;
    if (n_probes > 1 && cur.probe[1]) {
        if (n_iters < sizeof(iters) / sizeof(iters[0])) {
            read_ocr(cur.ocr);
            memcpy(cur.ram, avr->data + ram_addr, ram_len);
            iters[n_iters++] = cur;
        }
    } else {
        n_other++;
        if (cur.end - cur.start > other_max) {
            other_max = cur.end - cur.start;
        }
    }
}

int main(int argc, char **argv) {
    if (argc < 7 || argc > 5 + MAX_PROBES) {
        fprintf(stderr, "usage: %s elf loop ram_addr ram_len probe probe [probe...]\n", argv[0]);
        return 2;
    }
    uint32_t loop_pc = (uint32_t)strtoul(argv[2], NULL, 0);
    ram_addr = (uint32_t)strtoul(argv[3], NULL, 0);
    ram_len = (uint32_t)strtoul(argv[4], NULL, 0);
    n_probes = (uint32_t)(argc - 5);
    for (uint32_t k = 0; k < n_probes; ++k) {
        probe_pc[k] = (uint32_t)strtoul(argv[5 + k], NULL, 0);
    }
    if (ram_len > MAX_RAM) {
        return 2;
    }
    proto = fdopen(dup(1), "wb");
    if (!proto || dup2(2, 1) < 0) {
        return 2;
    }
    elf_firmware_t fw;
    memset(&fw, 0, sizeof(fw));
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "cannot read %s\n", argv[1]);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr) {
        fprintf(stderr, "simavr has no atmega2560\n");
        return 2;
    }
    avr_init(avr);
    fw.frequency = F_CPU;
    strcpy(fw.mmcu, "atmega2560");
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU;
    avr->log = 0;
    uint32_t flags = 0; /* no line printing on the console, no sleeping while the sketch polls */
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_output, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_xoff, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 6), on_trigger, NULL);
    echo_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 5);
    for (;;) {
        char op;
        read_exact(&op, 1);
        if (op == 'Q') {
            return 0;
        }
        if (op != 'R') {
            fprintf(stderr, "unknown request %d\n", op);
            return 2;
        }
        uint64_t until;
        uint32_t n;
        read_exact(&until, 8);
        read_exact(&echo_us, 2);
        read_exact(&n, 4);
        for (uint32_t i = 0; i < n; ++i) {
            uint8_t b;
            read_exact(&b, 1);
            if ((q_tail + 1) % MAX_QUEUE != q_head) {
                queue[q_tail] = b;
                q_tail = (q_tail + 1) % MAX_QUEUE;
            }
        }
        n_out = n_in = n_iters = n_other = 0;
        other_max = 0;
        int state = avr->state;
        while (avr->cycle < until && state != cpu_Done && state != cpu_Crashed) {
            if (q_head != q_tail && xon && avr->cycle >= next_inject) {
                if (n_in < MAX_EVENTS) {
                    in_cycles[n_in++] = avr->cycle;
                }
                avr_raise_irq(uart_in, queue[q_head]);
                q_head = (q_head + 1) % MAX_QUEUE;
                next_inject = avr->cycle + BYTE_CYCLES;
            }
            state = avr_run(avr);
            uint32_t pc = avr->pc;
            if (pc == loop_pc) {
                close_iteration(avr->cycle);
                memset(&cur, 0, sizeof(cur));
                cur.start = avr->cycle;
                have_cur = 1;
            } else if (have_cur) {
                for (uint32_t k = 0; k < n_probes; ++k) {
                    if (pc == probe_pc[k] && !cur.probe[k]) {
                        cur.probe[k] = avr->cycle;
                    }
                }
            }
        }
        uint64_t cycle = avr->cycle;
        uint8_t st = (uint8_t)state;
        put("O", 1);
        put(&cycle, 8);
        put(&st, 1);
        put(&n_out, 4);
        for (uint32_t i = 0; i < n_out; ++i) {
            uint64_t c = out_cycles[i];
            put(&out_bytes[i], 1);
            put(&c, 8);
        }
        put(&n_in, 4);
        for (uint32_t i = 0; i < n_in; ++i) {
            uint64_t c = in_cycles[i];
            put(&c, 8);
        }
        put(&n_iters, 4);
        for (uint32_t i = 0; i < n_iters; ++i) {
            put(&iters[i].start, 8);
            put(&iters[i].end, 8);
            put(iters[i].probe, 8 * n_probes);
            put(iters[i].ocr, 16);
            put(iters[i].ram, ram_len);
        }
        put(&n_other, 4);
        put(&other_max, 8);
        uint16_t ocr[8];
        read_ocr(ocr);
        put(ocr, 16);
        put(avr->data + ram_addr, ram_len);
        fflush(proto);
    }
}
