/* Every fixed size of the firmware core, in one place (docs/protocol.md, "Frames").
 *
 * A board may override the two buffer sizes with -D on its compiler line (the
 * ATmega328P build does, to spend less of its 2 KB); the protocol sizes it may not.
 */
#ifndef FW_LIMITS_H
#define FW_LIMITS_H

/* Protocol sizes: fixed by docs/protocol.md, shared with hil/protocol.py. */
#define FW_PROTOCOL_VERSION 1u
#define FW_LAYOUT_HASH 0x584c0f9bUL /* hil.protocol.LAYOUT_HASH; a test holds them equal */
#define FW_HEADER_LEN 4u
#define FW_CRC_LEN 2u
#define FW_MAX_PAYLOAD 48u
#define FW_MAX_BODY (FW_HEADER_LEN + FW_MAX_PAYLOAD + FW_CRC_LEN) /* 54 */
/* COBS adds one code byte per 254 data bytes, and one more to start: 55 for 54 */
#define FW_MAX_ENCODED_BODY (FW_MAX_BODY + 1u)
#define FW_MAX_WIRE (FW_MAX_ENCODED_BODY + 2u) /* 57, both delimiters */

/* A receiver drops any run of more than this many bytes between delimiters. */
#define FW_RX_RUN_MAX 64u

/* Bytes of encoded frames waiting for the UART. 256 holds a TELEMETRY (51 bytes on the
 * wire) plus the answers to a burst of HELLO/PING/SET_GAINS received within one tick;
 * a frame that does not fit whole is not queued and counts as an overrun. */
#ifndef FW_TX_CAP
#define FW_TX_CAP 256u
#endif

#if FW_TX_CAP < FW_MAX_WIRE
#error "FW_TX_CAP must hold at least one whole frame (57 bytes)"
#endif
#if FW_TX_CAP > 65535u
#error "FW_TX_CAP must fit the u16 ring indices"
#endif

#endif
