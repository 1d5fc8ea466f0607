/* Cycle counts of the firmware core on an ATmega328P, for simavr (see ../../README.md).
 *
 *     make -C firmware avr-timing      # builds this and runs it under simavr
 *
 * Timer1 runs at clk/1, so TCNT1 counts CPU cycles; an overflow interrupt extends it to
 * 32 bits. Each figure is the cycles between two reads of that clock around one call,
 * less the cycles of two reads with nothing between (printed as `overhead`). The core
 * runs as on the robot: armed, both wheels turning, the paper's gains (and once with a
 * derivative gain, the PID's longest path). The results go out on the UART, which
 * simavr prints; then the CPU sleeps with interrupts off, which ends the simulation.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <stdint.h>

#include "../diffbot_fw/src/core/fw.h"
#include "../diffbot_fw/board_328p.h"

static volatile uint16_t overflows;

ISR(TIMER1_OVF_vect) { overflows++; }

static uint32_t cycles(void) {
    uint16_t o, c;
    cli();
    o = overflows;
    c = TCNT1;
    if ((TIFR1 & _BV(TOV1)) && c < 0x8000u) o++; /* wrapped since interrupts went off */
    sei();
    return ((uint32_t)o << 16) | c;
}

static void putch(char ch) {
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UDR0 = (uint8_t)ch;
}

static void puts_(const char *s) {
    while (*s) putch(*s++);
}

static void put_u32(uint32_t v) {
    char b[11];
    uint8_t i = 0;
    do {
        b[i++] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v);
    while (i) putch(b[--i]);
}

static void field(const char *name, uint32_t v) {
    puts_(name);
    putch('=');
    put_u32(v);
    putch(' ');
}

static fw_state_t fw;

/* a HELLO and a COMMAND as the host sends them (docs/protocol.md's example frames) */
static const uint8_t HELLO[] = {0x00, 0x03, 0x01, 0x01, 0x01, 0x07, 0x4a, 0x43, 0xde, 0x3c, 0xb1, 0x4d, 0x00};
static const uint8_t COMMAND[] = {0x00, 0x04, 0x01, 0x10, 0x01, 0x01, 0x01, 0x03, 0xc0,
                                  0x3f, 0x01, 0x06, 0x40, 0xbf, 0x03, 0x11, 0x3d, 0x00};

#define N_TICKS 200u

int main(void) {
    uint32_t toggle, enc_isr, t0, t1, overhead, tick_max = 0, tick_sum = 0, tel, rx_cmd, rx_hello, tick_d_max = 0;
    uint8_t sink[64];
    uint16_t i;
    float dl, dr;
    fw_config_t cfg = fw_config_default();

    UCSR0B = _BV(TXEN0);
    TCCR1A = 0;
    TCCR1B = _BV(CS10);
    TIMSK1 = _BV(TOIE1);
    sei();

    t0 = cycles();
    t1 = cycles();
    overhead = t1 - t0;

    fw_init(&fw, &cfg);
    t0 = cycles();
    fw_rx_bytes(&fw, HELLO, sizeof HELLO, 0);
    t1 = cycles();
    rx_hello = t1 - t0 - overhead; /* includes building and queueing INFO */
    while (fw_tx_take(&fw, sink, sizeof sink)) {
    }
    t0 = cycles();
    fw_rx_bytes(&fw, COMMAND, sizeof COMMAND, 1000);
    t1 = cycles();
    rx_cmd = t1 - t0 - overhead;
    fw.streaming = 0; /* the ticks below without their TELEMETRY: measured apart */

    /* wheels turning at different, changing speeds, so every tick does float work */
    for (i = 0; i < N_TICKS; i++) {
        int32_t cl = (int32_t)i * 7 + (int32_t)(i & 3u), cr = -(int32_t)i * 5;
        uint32_t d;
        fw_command(&fw, 1.5f, -0.75f, FW_ENABLE | FW_ARM, (uint64_t)i * 5000u);
        t0 = cycles();
        fw_tick(&fw, cl, cr, (uint64_t)i * 5000u + 10u, &dl, &dr);
        t1 = cycles();
        d = t1 - t0 - overhead;
        tick_sum += d;
        if (d > tick_max) tick_max = d;
    }
    fw_set_gains(&fw, 0.0127f, 0.1573f, 0.001f);
    for (i = 0; i < N_TICKS; i++) {
        int32_t cl = (int32_t)i * 7 + (int32_t)(i & 3u), cr = -(int32_t)i * 5;
        uint32_t d;
        fw_command(&fw, 1.5f, -0.75f, FW_ENABLE | FW_ARM, (uint64_t)(N_TICKS + i) * 5000u);
        t0 = cycles();
        fw_tick(&fw, cl, cr, (uint64_t)(N_TICKS + i) * 5000u + 10u, &dl, &dr);
        t1 = cycles();
        d = t1 - t0 - overhead;
        if (d > tick_d_max) tick_d_max = d;
    }
    t0 = cycles();
    fw_send_telemetry(&fw, 123456789u);
    t1 = cycles();
    tel = t1 - t0 - overhead;

    /* the board's encoder interrupt (board_328p.c, linked with BOARD_NO_MAIN): an edge
     * made by toggling PD2 as an output, which raises the pin-change interrupt as an
     * encoder's edge would; less the same toggle with the interrupt masked */
    DDRD |= _BV(PD2);
    PCMSK2 = _BV(PCINT18);
    t0 = cycles();
    PIND = _BV(PD2);
    __asm__ volatile("nop\n\tnop");
    t1 = cycles();
    toggle = t1 - t0 - overhead;
    PCICR = _BV(PCIE2);
    t0 = cycles();
    PIND = _BV(PD2);
    __asm__ volatile("nop\n\tnop");
    t1 = cycles();
    enc_isr = t1 - t0 - overhead - toggle;

    field("overhead", overhead);
    field("tick_pi_mean", tick_sum / N_TICKS);
    field("tick_pi_max", tick_max);
    field("tick_pid_max", tick_d_max);
    field("telemetry", tel);
    field("rx_command", rx_cmd);
    field("rx_hello_info", rx_hello);
    field("telemetry_bytes", (uint32_t)fw_tx_pending(&fw));
    field("encoder_isr", enc_isr);
    field("armed", (uint32_t)fw_armed(&fw));
    puts_("\n");
    while (!(UCSR0A & _BV(TXC0))) {
    }
    cli();
    sleep_enable();
    sleep_cpu();
    for (;;) {
    }
}
