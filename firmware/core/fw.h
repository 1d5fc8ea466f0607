/* The robot's side of the serial protocol (docs/protocol.md), portable C99.
 *
 *     fw_state_t fw;                 the board owns the one state struct
 *     fw_config_t cfg = fw_config_default();
 *     fw_init(&fw, &cfg);
 *     fw_rx_bytes(&fw, buf, n, now_us);          bytes from the UART, any chunking
 *     fw_tick(&fw, counts_l, counts_r, now_us, &duty_l, &duty_r);   each timer period
 *     n = fw_tx_take(&fw, out, sizeof out);      bytes for the UART
 *
 * No heap, no globals, f32 only, nothing beyond <stdint.h> and <string.h>. Every
 * buffer is in fw_state_t and sized in fw_limits.h. Nothing here blocks or calls the
 * board back: the board hands in encoder counts, the microsecond clock and received
 * bytes, and takes out duties and bytes to send. Calls on one state are not reentrant:
 * a board that takes bytes in an interrupt queues them and calls fw_rx_bytes from the
 * same context as fw_tick.
 *
 * The wheel PID is docs/protocol.md's "The wheel PID": controllers/pid.py's float PI
 * with clamping anti-windup and the encoder differencing of twin/firmwares/dspic.py,
 * the same operations in the same order in f32 (tests hold the duties to the Python's
 * and to the document's worked example).
 */
#ifndef FW_H
#define FW_H

#include <stddef.h>
#include <stdint.h>

#include "fw_limits.h"

/* the firmware's own version, sent in INFO (the Python emulator says the same); 0.6: INFO
 * carries the wheel limit and the supply voltage; 0.7: TELEMETRY the command ticks, INFO
 * HELLO's nonce */
#define FW_VERSION_MAJOR 0u
#define FW_VERSION_MINOR 7u
#define FW_VERSION_PATCH 0u

/* message types */
#define FW_MSG_HELLO 0x01u
#define FW_MSG_INFO 0x02u
#define FW_MSG_COMMAND 0x10u
#define FW_MSG_SET_GAINS 0x11u
#define FW_MSG_PING 0x12u
#define FW_MSG_TELEMETRY 0x20u
#define FW_MSG_GAINS_ACK 0x21u
#define FW_MSG_PONG 0x22u

/* COMMAND flags */
#define FW_ENABLE 0x01u
#define FW_ARM 0x02u

/* TELEMETRY status bits */
#define FW_STATUS_ARMED 0x0001u
#define FW_STATUS_WATCHDOG 0x0002u
#define FW_STATUS_SAT_LEFT 0x0004u
#define FW_STATUS_SAT_RIGHT 0x0008u
#define FW_STATUS_COMMAND_REJECTED 0x0010u

#define FW_GAINS_OK 0u
#define FW_GAINS_REJECTED 1u

typedef struct {
    uint32_t encoder_cpr;      /* counts per wheel revolution, after quadrature and gearbox */
    uint16_t rate_hz;          /* PID and encoder sampling rate */
    uint16_t telemetry_every;  /* PID ticks per TELEMETRY frame (telemetry rate = rate_hz / this) */
    uint32_t watchdog_us;      /* no valid COMMAND for longer than this brakes and disarms */
    float kp, ki, kd;          /* duty per rad/s, per rad, per rad/s^2 */
    float wheel_limit_rad_s;   /* setpoints beyond this are clamped (rule 4); in INFO */
    float supply_voltage_v;    /* the H-bridge supply, V: duty 1 is this on the motor; in INFO */
} fw_config_t;

/* What the receiver did with every byte, by reason: the names and meanings of
 * hil.protocol.DecoderStats, so a test can hold the two decoders to each other. */
typedef struct {
    uint32_t frames;
    uint32_t bytes_in;
    uint32_t bytes_dropped;
    uint32_t oversize;
    uint32_t cobs_errors;
    uint32_t crc_failures;
    uint32_t version_mismatch;
    uint32_t unknown_type;
    uint32_t bad_length;
    uint32_t resyncs;
} fw_rx_stats_t;

typedef struct {
    float integral;    /* duty units */
    float derivative;  /* the filtered derivative term, duty units */
    float prev_error;  /* rad/s */
} fw_pid_t;

typedef struct {
    fw_config_t cfg;
    float dt_s;                  /* 1 / rate_hz */
    float rad_s_per_count;       /* 2 pi / cpr * rate: one count in one period, as rad/s */

    /* the wheels (twin/firmwares/dspic.py's DsPicFirmware) */
    float setpoint[2];
    float measured[2];
    float duty[2];
    int32_t counts[2];
    int32_t prev_counts[2];
    fw_pid_t pid[2];
    uint64_t last_command_us;
    uint32_t ticks;
    uint8_t have_prev_counts;
    uint8_t have_last_command;
    uint8_t armed;
    uint8_t watchdog_tripped;
    uint8_t saturated[2];

    /* the protocol (hil/robot/emulator.py's rules) */
    uint8_t streaming;           /* from the first HELLO on */
    uint8_t have_last_seq;       /* HELLO forgets the last applied COMMAND seq */
    uint8_t rejected;            /* COMMAND_REJECTED for the next TELEMETRY */
    uint8_t arm_seen;            /* some applied COMMAND has carried ARM since fw_init */
    uint16_t last_seq;
    uint16_t tx_seq;
    uint16_t telemetry_phase;    /* ticks until the next TELEMETRY, modulo telemetry_every */
    uint32_t stale_commands;
    uint32_t commands_applied;
    uint32_t command_tick;       /* ticks at the last applied COMMAND: TELEMETRY's command_ticks */
    uint32_t previous_ticks;     /* ticks the COMMAND before it ran: previous_command_ticks */
    uint32_t board_overruns;     /* bytes or frames the board lost (fw_overrun) */
    uint32_t tx_overruns;        /* frames that did not fit the transmit buffer */
    fw_rx_stats_t rx;

    /* receive: one run between delimiters */
    uint8_t run[FW_RX_RUN_MAX];
    uint8_t run_len;
    uint8_t discarding;          /* inside an oversize run: skip to the next 0x00 */

    /* transmit: a ring of whole encoded frames */
    uint8_t tx[FW_TX_CAP];
    uint16_t tx_head;            /* index of the oldest byte */
    uint16_t tx_count;
} fw_state_t;

/* The paper's firmware: 6400 counts/rev, 200 Hz PIDs, 100 Hz telemetry, 200 ms
 * watchdog, Table 1's gains, the 9.9 rad/s wheel limit, a 12 V supply. */
fw_config_t fw_config_default(void);

/* 0 on success; -1 when the config is unusable (a zero rate, cpr or telemetry_every,
 * a telemetry_every that does not divide rate_hz, gains not finite or negative, a
 * limit or a supply not finite or <= 0). The state is then left zeroed and disarmed. */
int fw_init(fw_state_t *fw, const fw_config_t *cfg);

/* The wheels' state only (Firmware.reset): PIDs, counts, duties, watchdog and ARM;
 * the protocol's session, counters and buffers stay. */
void fw_reset(fw_state_t *fw);

/* Bytes from the UART. Frames are acted on as they complete (INFO, GAINS_ACK and PONG
 * queued for transmit); now_us is the robot's clock for the watchdog and PONG.
 * Returns the number of frames accepted. */
size_t fw_rx_bytes(fw_state_t *fw, const uint8_t *buf, size_t n, uint64_t now_us);

/* The board lost n received bytes to its full buffer, or n frames it could not put on
 * the line: counted in TELEMETRY's `overruns`, which the protocol defines as both. */
void fw_overrun(fw_state_t *fw, uint32_t n);

/* One timer period: sample the encoders, the watchdog, both PIDs, and on telemetry
 * ticks (while streaming) a TELEMETRY frame queued for transmit. */
void fw_tick(fw_state_t *fw, int32_t counts_l, int32_t counts_r, uint64_t now_us, float *duty_l, float *duty_r);

/* A valid, newer setpoint (what the COMMAND handler calls after the sequence and range
 * rules; Firmware.command). Feeds the watchdog; ARM arms a disarmed robot and clears
 * WATCHDOG; no ENABLE stops and disarms. */
void fw_command(fw_state_t *fw, float w_left, float w_right, uint8_t flags, uint64_t now_us);

/* New gains from the next tick on, integrators kept. FW_GAINS_OK, or FW_GAINS_REJECTED
 * (gains unchanged) when one is not finite or is negative. */
uint8_t fw_set_gains(fw_state_t *fw, float kp, float ki, float kd);

/* Make the next fw_tick a telemetry tick: a board whose first tick only samples the
 * encoders at boot calls this to put telemetry on the ticks its clock counts from. */
void fw_sync_telemetry(fw_state_t *fw);

/* Queue one TELEMETRY frame of the current state now (fw_tick does this on its own;
 * exposed for the timing harness). 0 when queued, -1 when it did not fit. */
int fw_send_telemetry(fw_state_t *fw, uint64_t now_us);

/* Up to cap bytes for the UART, oldest first; returns how many were copied. */
size_t fw_tx_take(fw_state_t *fw, uint8_t *buf, size_t cap);
size_t fw_tx_pending(const fw_state_t *fw);

/* Accessors, for a harness that does not mirror fw_state_t's layout. */
uint16_t fw_status(const fw_state_t *fw);         /* as TELEMETRY carries it, without REJECTED */
int fw_armed(const fw_state_t *fw);
int fw_watchdog_tripped(const fw_state_t *fw);
int fw_saturated(const fw_state_t *fw, int side);
float fw_measured(const fw_state_t *fw, int side);
float fw_duty(const fw_state_t *fw, int side);
float fw_setpoint(const fw_state_t *fw, int side);
int32_t fw_counts(const fw_state_t *fw, int side);
uint32_t fw_ticks(const fw_state_t *fw);
int fw_last_command_us(const fw_state_t *fw, uint64_t *out);  /* 0 and *out, or -1: none yet */
/* one wheel's PID state (docs/protocol.md, "The wheel PID"): I, D (duty) and the last error (rad/s) */
void fw_pid_state(const fw_state_t *fw, int side, float *integral, float *derivative, float *prev_error);
int fw_streaming(const fw_state_t *fw);
int fw_arm_seen(const fw_state_t *fw);
uint32_t fw_stale_commands(const fw_state_t *fw);
uint32_t fw_commands_applied(const fw_state_t *fw);
uint32_t fw_overruns(const fw_state_t *fw);
uint32_t fw_dropped_frames(const fw_state_t *fw);  /* TELEMETRY's crc_failures, unwrapped */
void fw_rx_stats(const fw_state_t *fw, fw_rx_stats_t *out);
void fw_gains(const fw_state_t *fw, float *kp, float *ki, float *kd);
size_t fw_sizeof_state(void);
size_t fw_sizeof_config(void);

/* The framing pieces, for tests and for boards that want them. */
uint16_t fw_crc16(const uint8_t *data, size_t n);
/* COBS of n <= 254 bytes (all our frames are); returns the encoded length (n + 1). */
size_t fw_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* In place; returns the decoded length, or -1 when the run is not valid COBS. */
int fw_cobs_decode(uint8_t *buf, size_t n);

#endif
