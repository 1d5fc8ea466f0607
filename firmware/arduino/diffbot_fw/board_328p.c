/* The ATmega328P board: bare-metal avr-libc, 16 MHz, a TB6612FNG driver, two quadrature
 * encoders, the UART to the host. The core (firmware/core) does the rest.
 *
 * Pins (Arduino numbering):
 *   encoders  left A D2 (PD2), left B D4 (PD4), right A D3 (PD3), right B D7 (PD7):
 *             one pin-change interrupt decodes all four edges of both (x4)
 *   TB6612    PWMA D6 (OC0A), PWMB D5 (OC0B): Timer0 fast PWM at 62.5 kHz, inaudible
 *             and under the driver's 100 kHz;
 *             AIN1 D8 (PB0), AIN2 D9 (PB1), BIN1 D10 (PB2), BIN2 D11 (PB3), STBY D12 (PB4)
 *   UART      D0/D1 at BOARD_BAUD (default 250 000: exact from 16 MHz, where 115 200
 *             and 230 400 are 2 % and 3.5 % off)
 * Timer1 in CTC mode ticks at the firmware rate and is also the microsecond clock.
 *
 * Built two ways: bare metal with `make avr` (this file's main() below), or as the
 * Arduino sketch diffbot_fw.ino, which calls board_setup()/board_loop() and leaves
 * main() to the Arduino core (ARDUINO is defined there).
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <stdint.h>

#include "board_328p.h"
#include "src/core/fw.h"

#ifndef F_CPU
#define F_CPU 16000000UL
#endif
#ifndef BOARD_BAUD
#define BOARD_BAUD 250000UL
#endif
/* counts per wheel revolution after x4 decoding and the gearbox: the twin's 6400
 * (a 16-line encoder on the motor, 100:1); set it to the robot's */
#ifndef BOARD_ENCODER_CPR
#define BOARD_ENCODER_CPR 6400UL
#endif
#define BOARD_RX_RING 64u /* powers of two: the indices wrap with a mask */
#define BOARD_TX_RING 64u

static fw_state_t fw; /* the one state struct; the board owns it */

/* -- the clock: Timer1 counts 0.5 us steps up to one firmware period ------------------ */

#define T1_PRESCALE 8UL
#define T1_COUNTS_PER_US (F_CPU / T1_PRESCALE / 1000000UL) /* 2 */

static volatile uint32_t periods;      /* Timer1 compare matches since boot */
static volatile uint8_t tick_due;
static uint32_t period_us;

ISR(TIMER1_COMPA_vect) {
    periods++;
    tick_due = 1;
}

static uint64_t now_us(void) {
    uint32_t p;
    uint16_t c;
    uint8_t sreg = SREG;
    cli();
    p = periods;
    c = TCNT1;
    if (TIFR1 & _BV(OCF1A)) { /* a match not yet served: the count has restarted */
        p++;
        c = TCNT1;
    }
    SREG = sreg;
    return (uint64_t)p * period_us + c / T1_COUNTS_PER_US;
}

/* -- encoders: x4 quadrature on one pin-change interrupt --------------------------- */

/* unsigned, so that wrapping past 2^31 counts is defined; the core reads them as i32 */
static volatile uint32_t counts_l, counts_r;
static uint8_t last_pind;
/* (previous AB << 2 | new AB) -> step; 0 for no change or an impossible double step */
static const int8_t QUAD[16] = {0, 1, -1, 0, -1, 0, 0, 1, 1, 0, 0, -1, 0, -1, 1, 0};

ISR(PCINT2_vect) {
    uint8_t p = PIND;
    uint8_t ol = (uint8_t)(((last_pind >> 2) & 1u) << 1 | ((last_pind >> 4) & 1u));
    uint8_t nl = (uint8_t)(((p >> 2) & 1u) << 1 | ((p >> 4) & 1u));
    uint8_t orr = (uint8_t)(((last_pind >> 3) & 1u) << 1 | ((last_pind >> 7) & 1u));
    uint8_t nr = (uint8_t)(((p >> 3) & 1u) << 1 | ((p >> 7) & 1u));
    counts_l += (uint32_t)(int32_t)QUAD[(ol << 2) | nl];
    counts_r += (uint32_t)(int32_t)QUAD[(orr << 2) | nr];
    last_pind = p;
}

/* -- the motors: TB6612FNG --------------------------------------------------------- */

static void set_duty(uint8_t side, float duty) {
    /* duty 0 brakes (both inputs high: the driver shorts the winding), as the
     * protocol's watchdog asks; otherwise direction pins and a PWM of |duty| */
    uint8_t in1 = side ? PB2 : PB0, in2 = side ? PB3 : PB1;
    float mag = duty < 0.0f ? -duty : duty;
    uint8_t pwm = (uint8_t)(mag >= 1.0f ? 255u : (uint8_t)(mag * 255.0f + 0.5f));
    if (pwm == 0) {
        PORTB |= (uint8_t)(_BV(in1) | _BV(in2));
    } else if (duty > 0.0f) {
        PORTB = (uint8_t)((PORTB | _BV(in1)) & ~_BV(in2));
    } else {
        PORTB = (uint8_t)((PORTB | _BV(in2)) & ~_BV(in1));
    }
    if (side) {
        OCR0B = pwm;
    } else {
        OCR0A = pwm;
    }
}

/* -- the UART: rings both ways, served by its interrupts ------------------------------ */

static volatile uint8_t rx_ring[BOARD_RX_RING];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t rx_lost;
/* bytes the core has handed over, sent by the data-register-empty interrupt: the line
 * keeps going while the main loop is inside a tick (the core is not reentrant, so the
 * interrupt cannot take from it directly) */
static volatile uint8_t tx_ring[BOARD_TX_RING];
static volatile uint8_t tx_head, tx_tail;

ISR(USART_RX_vect) {
    uint8_t b = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (BOARD_RX_RING - 1u));
    if (next == rx_tail) {
        if (rx_lost < 255u) rx_lost++;
    } else {
        rx_ring[rx_head] = b;
        rx_head = next;
    }
}

ISR(USART_UDRE_vect) {
    if (tx_tail == tx_head) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0); /* nothing left: quiet until the loop adds more */
        return;
    }
    UDR0 = tx_ring[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1u) & (BOARD_TX_RING - 1u));
}

static void uart_init(void) {
    uint16_t ubrr = (uint16_t)((F_CPU / 8UL / BOARD_BAUD) - 1UL); /* U2X: 250 000 -> 7, exact */
    UCSR0A = _BV(U2X0);
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

/* -- set up and the main loop -------------------------------------------------------- */

void board_setup(void) {
    fw_config_t cfg = fw_config_default();
    cfg.encoder_cpr = BOARD_ENCODER_CPR;
    (void)fw_init(&fw, &cfg);
    period_us = 1000000UL / cfg.rate_hz;

    DDRB |= _BV(PB0) | _BV(PB1) | _BV(PB2) | _BV(PB3) | _BV(PB4);
    PORTB |= _BV(PB0) | _BV(PB1) | _BV(PB2) | _BV(PB3) | _BV(PB4); /* brake, driver out of standby */
    DDRD |= _BV(PD5) | _BV(PD6);
    TCCR0A = _BV(COM0A1) | _BV(COM0B1) | _BV(WGM01) | _BV(WGM00); /* fast PWM, non-inverting */
    TCCR0B = _BV(CS00);                                          /* clk/1: 62.5 kHz */
    OCR0A = OCR0B = 0;

    PORTD |= _BV(PD2) | _BV(PD3) | _BV(PD4) | _BV(PD7); /* pull-ups for open-collector encoders */
    last_pind = PIND;
    PCMSK2 = _BV(PCINT18) | _BV(PCINT19) | _BV(PCINT20) | _BV(PCINT23);
    PCICR = _BV(PCIE2);

    TCCR1A = 0;
    TCCR1B = _BV(WGM12) | _BV(CS11); /* CTC, clk/8 */
    OCR1A = (uint16_t)(F_CPU / T1_PRESCALE / cfg.rate_hz - 1UL);
    TIMSK1 = _BV(OCIE1A);

    uart_init();
    sei();
}

void board_loop(void) {
    uint8_t buf[BOARD_RX_RING];
    uint8_t n = 0, lost;
    cli();
    while (rx_tail != rx_head) {
        buf[n++] = rx_ring[rx_tail];
        rx_tail = (uint8_t)((rx_tail + 1u) & (BOARD_RX_RING - 1u));
    }
    lost = rx_lost;
    rx_lost = 0;
    sei();
    if (lost) fw_overrun(&fw, lost);
    if (n) (void)fw_rx_bytes(&fw, buf, n, now_us());

    if (tick_due) {
        int32_t cl, cr;
        float dl, dr;
        uint64_t t;
        tick_due = 0;
        t = now_us(); /* the sample's time: TELEMETRY carries it */
        cli();
        cl = (int32_t)counts_l;
        cr = (int32_t)counts_r;
        sei();
        fw_tick(&fw, cl, cr, t, &dl, &dr);
        set_duty(0, dl);
        set_duty(1, dr);
    }

    for (;;) { /* move what the core queued into the interrupt's ring, while it has room */
        uint8_t next = (uint8_t)((tx_head + 1u) & (BOARD_TX_RING - 1u)), b;
        if (next == tx_tail || !fw_tx_take(&fw, &b, 1)) break;
        tx_ring[tx_head] = b;
        tx_head = next;
        UCSR0B |= _BV(UDRIE0);
    }
}

/* BOARD_NO_MAIN: the timing harness links this file for its interrupts */
#if !defined(ARDUINO) && !defined(BOARD_NO_MAIN)
int main(void) {
    board_setup();
    for (;;) board_loop();
}
#endif
