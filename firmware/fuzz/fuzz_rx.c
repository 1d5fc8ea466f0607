/* A fuzz target for the core's receive path, for libFuzzer or for the driver below.
 *
 *     make -C firmware fuzz          # clang -fsanitize=fuzzer,address,undefined, if clang is there
 *     make -C firmware fuzz-gcc      # gcc with ASan and UBSan, and this file's own driver
 *
 * Each input is split into chunks (its first byte picks the chunk size) and fed to one
 * state, with a PID tick after each chunk, so frames that pass (COMMAND, HELLO,
 * SET_GAINS, PING) act and answer. After every chunk the target checks what the core
 * promises whatever it is fed: the run buffer within 64 bytes, the transmit ring within
 * its capacity, every byte counted in, and every frame it sends well-formed (valid
 * COBS, the right CRC and version); after the input, the duties finite and in [-1, 1].
 * A broken promise aborts, which both drivers report as a crash.
 */
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/fw.h"

static void check(int ok, const char *what) {
    if (!ok) {
        fprintf(stderr, "fuzz_rx: broken promise: %s\n", what);
        abort();
    }
}

static void check_sent(fw_state_t *fw) {
    uint8_t out[FW_TX_CAP];
    size_t n = fw_tx_take(fw, out, sizeof out), i = 0;
    check(n == 0 || out[0] == 0, "a transmitted frame starts with 0x00");
    while (i < n) {
        size_t start, len;
        int body;
        while (i < n && out[i] == 0) i++;
        start = i;
        while (i < n && out[i] != 0) i++;
        len = i - start;
        if (len == 0) break;
        check(i < n, "a transmitted frame ends with 0x00");
        check(len <= FW_MAX_ENCODED_BODY, "a transmitted frame fits 55 bytes");
        body = fw_cobs_decode(out + start, len);
        check(body >= (int)(FW_HEADER_LEN + FW_CRC_LEN), "a transmitted frame is valid COBS");
        check(out[start] == FW_PROTOCOL_VERSION, "a transmitted frame carries version 1");
        check(fw_crc16(out + start, (size_t)body - FW_CRC_LEN) ==
                  (uint16_t)(out[start + body - 2] | (out[start + body - 1] << 8)),
              "a transmitted frame's CRC is right");
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    static fw_state_t fw;
    fw_config_t cfg = fw_config_default();
    size_t i = 1, chunk;
    uint32_t k = 0;
    float dl = 0.0f, dr = 0.0f;
    if (size == 0) return 0;
    check(fw_init(&fw, &cfg) == 0, "the default config is accepted");
    chunk = (size_t)(data[0] % 64u) + 1u;
    while (i < size) {
        size_t n = size - i < chunk ? size - i : chunk;
        uint64_t t = (uint64_t)k * 5000u;
        fw_rx_bytes(&fw, data + i, n, t);
        i += n;
        check(fw.run_len <= FW_RX_RUN_MAX, "the run buffer stays within 64 bytes");
        check(fw.tx_count <= FW_TX_CAP, "the transmit ring stays within its capacity");
        check(fw.rx.bytes_in == (uint32_t)(i - 1), "every byte is counted in");
        fw_tick(&fw, (int32_t)(k * 3u), -(int32_t)k, t + 1000u, &dl, &dr);
        check(dl >= -1.0f && dl <= 1.0f && dr >= -1.0f && dr <= 1.0f, "duties are finite and in [-1, 1]");
        check_sent(&fw);
        k++;
    }
    return 0;
}

#ifndef FUZZ_LIBFUZZER
/* Without libFuzzer: random inputs grown from valid frames (the document's HELLO,
 * COMMAND, SET_GAINS and PING), mutated by bit flips, byte changes, insertions,
 * deletions and splices, plus plain random bytes. `fuzz_rx_gcc N SEED` runs N inputs. */
static uint64_t rng_state = 88172645463325252ULL;

static uint32_t rnd(void) {
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)(rng_state >> 16);
}

static const uint8_t SEEDS[] = {
    0x00, 0x03, 0x01, 0x01, 0x01, 0x07, 0x32, 0x3a, 0x85, 0x98, 0xb5, 0xeb, 0x00, 0x00, 0x04, 0x01, 0x10, 0x01,
    0x01, 0x01, 0x03, 0xc0, 0x3f, 0x01, 0x06, 0x40, 0xbf, 0x03, 0x11, 0x3d, 0x00, 0x00, 0x04, 0x01, 0x11, 0x02,
    0x09, 0x0a, 0xd7, 0xa3, 0x3c, 0xcd, 0xcc, 0x4c, 0x3e, 0x01, 0x01, 0x01, 0x03, 0x3d, 0x8e, 0x00, 0x00, 0x04,
    0x01, 0x12, 0x03, 0x05, 0x15, 0xcd, 0x5b, 0x07, 0x01, 0x01, 0x01, 0x03, 0x3a, 0xfe, 0x00,
};

int main(int argc, char **argv) {
    long runs = argc > 1 ? atol(argv[1]) : 100000L, r;
    static uint8_t buf[4096];
    if (argc > 2) rng_state ^= (uint64_t)atol(argv[2]) * 0x9E3779B97F4A7C15ULL;
    for (r = 0; r < runs; r++) {
        size_t n = 1, j, m;
        buf[0] = (uint8_t)rnd();
        if (rnd() % 8u == 0) {
            n += rnd() % 600u;
            for (j = 1; j < n; j++) buf[j] = (uint8_t)rnd();
        } else {
            m = 1u + rnd() % 30u; /* some frames, back to back */
            for (j = 0; j < m && n + sizeof SEEDS < sizeof buf; j++) {
                memcpy(buf + n, SEEDS, sizeof SEEDS);
                n += sizeof SEEDS;
            }
            m = rnd() % 12u;
            for (j = 0; j < m; j++) {
                size_t at = 1u + rnd() % (n - 1u);
                switch (rnd() % 5u) {
                    case 0: buf[at] ^= (uint8_t)(1u << (rnd() % 8u)); break;
                    case 1: buf[at] = (uint8_t)rnd(); break;
                    case 2:
                        if (n < sizeof buf) {
                            memmove(buf + at + 1, buf + at, n - at);
                            buf[at] = (uint8_t)rnd();
                            n++;
                        }
                        break;
                    case 3:
                        memmove(buf + at, buf + at + 1, n - at - 1u);
                        n--;
                        break;
                    default: { /* a run of non-zero bytes: the oversize path */
                        size_t len = rnd() % 100u, q;
                        for (q = 0; q < len && at + q < n; q++) buf[at + q] = (uint8_t)(1u + rnd() % 255u);
                    }
                }
                if (n < 2) break;
            }
        }
        LLVMFuzzerTestOneInput(buf, n);
    }
    printf("fuzz_rx: %ld inputs, no promise broken\n", runs);
    return 0;
}
#endif
