/*
 * psn_proto.h - firmware side of the PSN board-host wire protocol, version 1.
 *
 * The specification is firmware_protocol/PROTOCOL.md. This codec is C99, uses no malloc and no
 * global state, and carries its own COBS and CRC-16/CCITT-FALSE. It encodes every board-to-host
 * message and decodes every host-to-board command. Drop psn_proto.h and psn_proto.c into the
 * firmware project.
 *
 * Frame (before COBS), all integers little-endian except the CRC:
 *
 *   off  size  field
 *   0    u8    protocol version (PSN_PROTOCOL_VERSION)
 *   1    u8    message type (psn_msg_type)
 *   2    u32   sequence number, one counter per sender, +1 per frame, wraps at 2^32
 *   6    P     payload
 *   6+P  u16   CRC-16/CCITT-FALSE over bytes 0..5+P, big-endian
 *
 * On the wire: COBS(frame) followed by one 0x00.
 *
 * Transmit:  uint8_t wire[PSN_MAX_WIRE]; size_t n = psn_encode_samples(wire, seq++, &s);
 *            if (n) uart_write(wire, n);          (n == 0: a field was out of range)
 * Receive:   psn_rx_t rx; psn_rx_init(&rx);
 *            for each received byte b:
 *              switch (psn_rx_push(&rx, b, &cmd)) {
 *              case PSN_RX_COMMAND: execute cmd, then send ACK or NACK(cmd.type, cmd.seq, ...)
 *              case PSN_RX_REJECT:  send NACK(cmd.type, cmd.seq, cmd.error, cmd.detail)
 *              case PSN_RX_DROP:    status.rx_errors++ (no reply: the frame is unreadable)
 *              case PSN_RX_NONE:    break;
 *              }
 */
#ifndef PSN_PROTO_H
#define PSN_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define PSN_PROTOCOL_VERSION 1u
#define PSN_MAX_CHANNELS 64u
#define PSN_MAX_GAINS 16u
#define PSN_MAX_LOG_BYTES 240u
#define PSN_HEADER_BYTES 6u
#define PSN_CRC_BYTES 2u
#define PSN_MAX_PAYLOAD (5u + 6u * PSN_MAX_CHANNELS)                    /* 389 */
#define PSN_MAX_RAW (PSN_HEADER_BYTES + PSN_MAX_PAYLOAD + PSN_CRC_BYTES) /* 397 */
#define PSN_MAX_ENCODED (PSN_MAX_RAW + (PSN_MAX_RAW + 253u) / 254u)     /* 399 */
#define PSN_MAX_WIRE (PSN_MAX_ENCODED + 1u)                             /* 400 */
/* Receive buffer: commands are at most 20 raw / 21 COBS bytes; longer input is dropped. */
#define PSN_RX_CAP 32u
/* Consecutive well-formed command frames of one foreign version before the receiver answers
 * them with NACK VERSION_MISMATCH; fewer are line noise (PROTOCOL.md section 6). */
#define PSN_VERSION_RUN 3u
#define PSN_ALL_CHANNELS 0xFFu
#define PSN_GAIN_AUTO 0xFFu

typedef enum {
    PSN_INFO = 0x01,
    PSN_SAMPLES = 0x02,
    PSN_STATUS = 0x03,
    PSN_ACK = 0x04,
    PSN_NACK = 0x05,
    PSN_LOG = 0x06,
    PSN_SIM_TRUTH = 0x7F, /* simulated board only */
    PSN_GET_INFO = 0x81,
    PSN_START = 0x82,
    PSN_STOP = 0x83,
    PSN_SET_GAIN = 0x84,
    PSN_PING = 0x85
} psn_msg_type;

typedef enum {
    PSN_OK = 0,
    PSN_UNKNOWN_COMMAND = 1,
    PSN_BAD_LENGTH = 2,
    PSN_BAD_ARGUMENT = 3,
    PSN_BAD_STATE = 4,
    PSN_VERSION_MISMATCH = 5
} psn_error;

/* Per-channel flag bits (as in Python's ChannelFlag; on the wire they sit in bits 4-5). */
#define PSN_FLAG_SATURATED 0x01u
#define PSN_FLAG_AMBIENT_OVERLOAD 0x02u

typedef struct {
    uint8_t fw_major, fw_minor, fw_patch;
    uint32_t board_id;
    uint8_t n_channels;      /* 1..64 */
    uint8_t adc_bits;        /* 1..16 */
    uint16_t max_rate_hz;    /* Hz */
    float full_scale_mv;     /* ADC full scale, mV */
    uint8_t simulated;       /* 0 for real hardware */
    uint8_t n_gains;         /* 1..16 */
    float gains[PSN_MAX_GAINS];
} psn_info_t;

typedef struct {
    uint32_t t_us; /* board time of the sweep start, µs */
    uint8_t n;     /* channels in this frame, 1..64 */
    uint8_t channel[PSN_MAX_CHANNELS];    /* strictly ascending, < 64 */
    uint16_t offset_us[PSN_MAX_CHANNELS]; /* sample time after t_us, µs */
    uint16_t count[PSN_MAX_CHANNELS];     /* raw ADC count */
    uint8_t gain_idx[PSN_MAX_CHANNELS];   /* 0..15 */
    uint8_t flags[PSN_MAX_CHANNELS];      /* PSN_FLAG_* bits */
} psn_samples_t;

typedef struct {
    uint64_t uptime_us;
    uint32_t overruns, dropped_tx, rx_errors;
    uint8_t state; /* 0 idle, 1 streaming */
    uint16_t rate_hz;
    uint64_t channel_mask;
} psn_status_t;

typedef struct {
    uint32_t t_us;
    double q1, q1_dot, q2, q2_dot, lam; /* mm, mm/s, mm, mm/s, 1 (gripper frame) */
} psn_sim_truth_t;

/* A decoded host command. type/seq are valid for PSN_RX_COMMAND and PSN_RX_REJECT. */
typedef struct {
    uint8_t type;   /* psn_msg_type as received */
    uint8_t version;/* the frame's version byte as received */
    uint32_t seq;   /* the command frame's sequence number (echo it in ACK/NACK) */
    psn_error error;/* PSN_RX_REJECT: the NACK code */
    uint32_t detail;/* PSN_RX_REJECT: the NACK detail */
    union {
        struct { uint16_t rate_hz; uint64_t channel_mask; uint8_t auto_gain; uint8_t fixed_gain_idx; } start;
        struct { uint8_t channel; uint8_t gain_idx; /* PSN_GAIN_AUTO = automatic */ } set_gain;
        struct { uint32_t token; } ping;
    } u;
} psn_cmd_t;

typedef enum {
    PSN_RX_NONE = 0,    /* byte consumed, no frame complete */
    PSN_RX_COMMAND = 1, /* a well-formed command is in *cmd */
    PSN_RX_REJECT = 2,  /* an intact frame that must be NACKed with cmd->error */
    PSN_RX_DROP = 3     /* an unreadable frame (COBS, CRC, length): count it, no reply */
} psn_rx_status;

typedef struct {
    uint8_t buf[PSN_RX_CAP];
    size_t len;
    uint8_t overflow;
    uint8_t foreign_ver; /* version byte of the current run of foreign frames */
    uint8_t foreign_run; /* well-formed foreign frames since the last own-version frame */
} psn_rx_t;

/* CRC-16/CCITT-FALSE step: poly 0x1021, MSB first; start with crc = 0xFFFF. */
uint16_t psn_crc16(const uint8_t *p, size_t n, uint16_t crc);
/* COBS-encode n bytes; dst needs n + n/254 + 1 bytes. Returns the encoded length (no 0x00). */
size_t psn_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst);
/* COBS-decode n bytes (no 0x00 inside) into dst (cap bytes). Returns 0 and sets *out_n, or -1. */
int psn_cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap, size_t *out_n);

/* Encoders: write a whole wire frame (COBS + 0x00) into out[PSN_MAX_WIRE] and return its
 * length, or return 0 (out untouched) when a field is out of range. */
size_t psn_encode_info(uint8_t *out, uint32_t seq, const psn_info_t *info);
size_t psn_encode_samples(uint8_t *out, uint32_t seq, const psn_samples_t *s);
size_t psn_encode_status(uint8_t *out, uint32_t seq, const psn_status_t *st);
size_t psn_encode_ack(uint8_t *out, uint32_t seq, uint8_t cmd_type, uint32_t cmd_seq, uint32_t detail);
size_t psn_encode_nack(uint8_t *out, uint32_t seq, uint8_t cmd_type, uint32_t cmd_seq, psn_error code,
                       uint32_t detail);
size_t psn_encode_log(uint8_t *out, uint32_t seq, uint8_t level, const char *text, size_t text_len);
size_t psn_encode_sim_truth(uint8_t *out, uint32_t seq, const psn_sim_truth_t *t);

/* Receiver. psn_rx_push answers a CRC-valid frame of another version with PSN_RX_REJECT
 * (VERSION_MISMATCH) only when it is a well-formed command (known type, right length) and the
 * PSN_VERSION_RUN-th such frame of that version in a row; before that, and for a malformed
 * one, it is PSN_RX_DROP: line noise can pass the CRC, a host of another version repeats. */
void psn_rx_init(psn_rx_t *rx);
psn_rx_status psn_rx_push(psn_rx_t *rx, uint8_t byte, psn_cmd_t *cmd);
/* Decode one COBS-encoded frame (delimiter removed), statelessly: a well-formed frame of
 * another version is PSN_RX_REJECT with VERSION_MISMATCH, a malformed one PSN_RX_DROP. */
psn_rx_status psn_decode_command(const uint8_t *enc, size_t n, psn_cmd_t *cmd);
/* Check a decoded START against the board's limits: PSN_OK or PSN_BAD_ARGUMENT. */
psn_error psn_check_start(const psn_cmd_t *cmd, uint8_t n_channels, uint8_t n_gains, uint16_t max_rate_hz);

#ifdef __cplusplus
}
#endif
#endif /* PSN_PROTO_H */
