/* What a host build of the core adds for the twin; never flashed, never needed by a board.
 *
 * The layouts by field name: twin/firmwares/fwcore.py mirrors fw_state_t in ctypes so that
 * Python and the compiled plant work on one state struct, and holds its mirror to these
 * tables before the first call (sizes, or offsets by position, would not see two fields of
 * one type swapped). And fw_tick in the signature the compiled plant calls a firmware tick
 * through (twin/core/csrc/plant.c's tw_tick_fn): the plant's counts and clock as a board's
 * timer interrupt would hand them in.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#include "fw.h"

typedef struct {
    const char *name; /* NULL ends a table */
    size_t offset;
} fw_field_t;

#define OFF(T, f) {#f, offsetof(T, f)}

size_t fw_pid_size(void) { return sizeof(fw_pid_t); }
size_t fw_rx_stats_size(void) { return sizeof(fw_rx_stats_t); }
size_t fw_state_size(void) { return sizeof(fw_state_t); }
size_t fw_config_size(void) { return sizeof(fw_config_t); }

const fw_field_t fw_config_fields[] = {
    OFF(fw_config_t, encoder_cpr), OFF(fw_config_t, rate_hz), OFF(fw_config_t, telemetry_every),
    OFF(fw_config_t, watchdog_us), OFF(fw_config_t, kp), OFF(fw_config_t, ki), OFF(fw_config_t, kd),
    OFF(fw_config_t, wheel_limit_rad_s), OFF(fw_config_t, supply_voltage_v), {NULL, 0}};

const fw_field_t fw_pid_fields[] = {
    OFF(fw_pid_t, integral), OFF(fw_pid_t, derivative), OFF(fw_pid_t, prev_error), {NULL, 0}};

const fw_field_t fw_rx_stats_fields[] = {
    OFF(fw_rx_stats_t, frames), OFF(fw_rx_stats_t, bytes_in), OFF(fw_rx_stats_t, bytes_dropped),
    OFF(fw_rx_stats_t, oversize), OFF(fw_rx_stats_t, cobs_errors), OFF(fw_rx_stats_t, crc_failures),
    OFF(fw_rx_stats_t, version_mismatch), OFF(fw_rx_stats_t, unknown_type), OFF(fw_rx_stats_t, bad_length),
    OFF(fw_rx_stats_t, resyncs), {NULL, 0}};

const fw_field_t fw_state_fields[] = {
    OFF(fw_state_t, cfg), OFF(fw_state_t, dt_s), OFF(fw_state_t, rad_s_per_count), OFF(fw_state_t, setpoint),
    OFF(fw_state_t, measured), OFF(fw_state_t, duty), OFF(fw_state_t, counts), OFF(fw_state_t, prev_counts),
    OFF(fw_state_t, pid), OFF(fw_state_t, last_command_us), OFF(fw_state_t, ticks),
    OFF(fw_state_t, have_prev_counts), OFF(fw_state_t, have_last_command), OFF(fw_state_t, armed),
    OFF(fw_state_t, watchdog_tripped), OFF(fw_state_t, saturated), OFF(fw_state_t, streaming),
    OFF(fw_state_t, have_last_seq), OFF(fw_state_t, rejected), OFF(fw_state_t, arm_seen),
    OFF(fw_state_t, last_seq), OFF(fw_state_t, tx_seq), OFF(fw_state_t, telemetry_phase),
    OFF(fw_state_t, stale_commands), OFF(fw_state_t, commands_applied), OFF(fw_state_t, command_tick), OFF(fw_state_t, previous_ticks),
    OFF(fw_state_t, board_overruns),
    OFF(fw_state_t, tx_overruns), OFF(fw_state_t, rx), OFF(fw_state_t, run), OFF(fw_state_t, run_len),
    OFF(fw_state_t, discarding), OFF(fw_state_t, tx), OFF(fw_state_t, tx_head), OFF(fw_state_t, tx_count),
    {NULL, 0}};

/* The plant's encoder counts are whole counts since the start, in 64 bits; a board's
 * counter register holds their low 32 bits (through u32, where wrapping is defined; the
 * conversion to i32 is the two's-complement one of every compiler the twin builds with).
 * The clock: whole microseconds, round(now_s * 1e6) as Python rounds (nearbyint rounds
 * half to even in the default mode), never before 0. */
void fw_tick_twin(void *state, int64_t counts_l, int64_t counts_r, double now_s, double *duty_l, double *duty_r) {
    float l, r;
    double us = nearbyint(now_s * 1e6);
    fw_tick((fw_state_t *)state, (int32_t)(uint32_t)(uint64_t)counts_l, (int32_t)(uint32_t)(uint64_t)counts_r,
            us > 0.0 ? (uint64_t)us : 0u, &l, &r);
    *duty_l = l;
    *duty_r = r;
}
