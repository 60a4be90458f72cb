/* simavr harness of the DNN-CPG (meped_rl/export/c/avr.py builds and runs it): runs the policy as
 * the firmware's loop does on the recorded inputs of sim_inputs.h (between steps the terms of the
 * observation's joint fields, dnn_cpg_prepare; then set the command and step) and prints, per step, the
 * cycles of dnn_cpg_set_command and dnn_cpg_step (Timer1 at the CPU clock),
 * whether the command was encoded (it differed from the one before), and the joint targets; at the
 * end the peak stack depth (the free RAM is painted at start-up) and the policy state's size.
 * Output on USART0:
 *   S <step> <command cycles> <step cycles> <encoded> <target 0> ... <target A-1>
 *   R <step> <dnn_cpg_prepare cycles>
 *   P <step> <cycles between MARK k-1 and k, k = 1..7>   (profile build, -DDNN_CPG_PROFILE: dnn_cpg.c)
 *   E <step> <cycles between MARK k-1 and k, k = 9..11>  (profile build, a step whose command was encoded)
 *   STACK <bytes used below RAMEND at the deepest>
 *   STATE <sizeof(dnn_cpg_t)>
 * then the CPU sleeps with interrupts off, which ends the simulation. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <stdio.h>

#include "dnn_cpg.h"
#include "sim_inputs.h"

#define PAINT 0xC5

extern uint8_t _end;

static int uart_putc(char c, FILE *f) {
    (void)f;
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UDR0 = (uint8_t)c;
    return 0;
}
static FILE uart = FDEV_SETUP_STREAM(uart_putc, NULL, _FDEV_SETUP_WRITE);

static volatile uint16_t overflows;
ISR(TIMER1_OVF_vect) { overflows++; }

static uint32_t cycles(void) {
    uint8_t sreg = SREG;
    cli();
    uint16_t t = TCNT1, o = overflows;
    if ((TIFR1 & _BV(TOV1)) && t < 0x8000) {
        o++;
    }
    SREG = sreg;
    return ((uint32_t)o << 16) | t;
}

/* Paint the free RAM between the end of .bss and the current stack (minus a margin) before main. */
__attribute__((naked, used, section(".init8"))) static void paint_ram(void) {
    uint8_t *p = &_end;
    while (p < (uint8_t *)SP - 32) {
        *p++ = PAINT;
    }
}

static uint16_t stack_used(void) {
    const uint8_t *p = &_end;
    while (p <= (const uint8_t *)RAMEND && *p == PAINT) {
        ++p;
    }
    return (uint16_t)((const uint8_t *)RAMEND + 1 - p);
}

static dnn_cpg_t policy;

#ifdef DNN_CPG_PROFILE
#define N_MARKS 12
static uint32_t marks[N_MARKS];
void dnn_cpg_mark(uint8_t stage) { marks[stage] = cycles(); }
#endif

int main(void) {
    stdout = &uart;
    UBRR0 = 8;
    UCSR0B = _BV(TXEN0);
    TCCR1A = 0;
    TCCR1B = _BV(CS10);
    TIMSK1 = _BV(TOIE1);
    sei();
    float obs[DNN_CPG_OBS_DIM], cmd[DNN_CPG_MOTION_DIM];
    int16_t target[DNN_CPG_ACTION_DIM];
    for (uint16_t i = 0; i < SIM_STEPS; ++i) {
        memcpy_P(obs, SIM_OBS[i], sizeof(obs));
        memcpy_P(cmd, SIM_CMD[i], sizeof(cmd));
        if (pgm_read_byte(SIM_RESET + i)) {
            dnn_cpg_reset(&policy);
        }
        uint32_t tp = cycles();
        dnn_cpg_prepare(&policy, obs);
        uint32_t t0 = cycles();
        uint8_t encoded = dnn_cpg_set_command(&policy, cmd);
        uint32_t t1 = cycles();
        dnn_cpg_step(&policy, obs, target);
        uint32_t t2 = cycles();
#ifdef DNN_CPG_PROFILE
        if (encoded) {
            printf("E %u %lu %lu %lu\n", i, (unsigned long)(marks[9] - marks[8]), (unsigned long)(marks[10] - marks[9]),
                   (unsigned long)(marks[11] - marks[10]));
        }
#endif
        printf("S %u %lu %lu %u", i, (unsigned long)(t1 - t0), (unsigned long)(t2 - t1), encoded);
        for (uint8_t j = 0; j < DNN_CPG_ACTION_DIM; ++j) {
            printf(" %d", target[j]);
        }
        printf("\nR %u %lu\n", i, (unsigned long)(t0 - tp));
#ifdef DNN_CPG_PROFILE
        printf("P %u", i);
        for (uint8_t k = 1; k < 8; ++k) {
            printf(" %lu", (unsigned long)(marks[k] - marks[k - 1]));
        }
        printf("\n");
#endif
    }
    printf("STACK %u\nSTATE %u\n", stack_used(), dnn_cpg_sizeof());
    cli();
    sleep_cpu();
    return 0;
}
