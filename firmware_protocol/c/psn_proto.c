/*
 * psn_proto.c - firmware side of the PSN board-host wire protocol (see psn_proto.h, PROTOCOL.md).
 * C99, no malloc, no globals; byte order is written explicitly, so it runs on any endianness.
 */
#include "psn_proto.h"

#include <string.h>

uint16_t psn_crc16(const uint8_t *p, size_t n, uint16_t crc)
{
    while (n--) {
        crc ^= (uint16_t)((uint16_t)(*p++) << 8);
        for (int i = 0; i < 8; i++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t psn_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst)
{
    size_t out = 1, code_pos = 0;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (src[i] == 0) {
            dst[code_pos] = code;
            code_pos = out++;
            code = 1;
        } else {
            dst[out++] = src[i];
            code++;
            if (code == 0xFFu) {
                dst[code_pos] = code;
                if (i + 1 == n)
                    return out; /* a full block ends the data: no trailing code byte */
                code_pos = out++;
                code = 1;
            }
        }
    }
    dst[code_pos] = code;
    return out;
}

int psn_cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap, size_t *out_n)
{
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = src[i++];
        if (code == 0)
            return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (i >= n || src[i] == 0 || o >= cap)
                return -1;
            dst[o++] = src[i++];
        }
        if (code != 0xFFu && i < n) {
            if (o >= cap)
                return -1;
            dst[o++] = 0;
        }
    }
    *out_n = o;
    return 0;
}

/* ---- little-endian writers/readers ---------------------------------------------------- */

static uint8_t *put8(uint8_t *p, uint8_t v) { *p = v; return p + 1; }
static uint8_t *put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}
static uint8_t *put32(uint8_t *p, uint32_t v)
{
    for (int i = 0; i < 4; i++)
        p[i] = (uint8_t)(v >> (8 * i));
    return p + 4;
}
static uint8_t *put64(uint8_t *p, uint64_t v)
{
    for (int i = 0; i < 8; i++)
        p[i] = (uint8_t)(v >> (8 * i));
    return p + 8;
}
static uint8_t *putf32(uint8_t *p, float f)
{
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    return put32(p, u);
}
static uint8_t *putf64(uint8_t *p, double d)
{
    uint64_t u;
    memcpy(&u, &d, sizeof u);
    return put64(p, u);
}
static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static uint64_t get64(const uint8_t *p) { return (uint64_t)get32(p) | ((uint64_t)get32(p + 4) << 32); }

/* ---- frame builder --------------------------------------------------------------------- */

/* Writes the header into raw, returns a pointer to the payload. */
static uint8_t *begin(uint8_t *raw, uint8_t type, uint32_t seq)
{
    raw[0] = (uint8_t)PSN_PROTOCOL_VERSION;
    raw[1] = type;
    return put32(raw + 2, seq);
}

/* Appends the CRC to raw[0..end), COBS-encodes into out and appends the delimiter. */
static size_t finish(uint8_t *out, uint8_t *raw, const uint8_t *end)
{
    size_t n = (size_t)(end - raw);
    uint16_t crc = psn_crc16(raw, n, 0xFFFFu);
    raw[n++] = (uint8_t)(crc >> 8);
    raw[n++] = (uint8_t)crc;
    size_t m = psn_cobs_encode(raw, n, out);
    out[m++] = 0;
    return m;
}

size_t psn_encode_info(uint8_t *out, uint32_t seq, const psn_info_t *info)
{
    uint8_t raw[PSN_MAX_RAW];
    if (info->n_channels < 1 || info->n_channels > PSN_MAX_CHANNELS || info->adc_bits < 1 ||
        info->adc_bits > 16 || info->n_gains < 1 || info->n_gains > PSN_MAX_GAINS)
        return 0;
    uint8_t *p = begin(raw, PSN_INFO, seq);
    p = put8(p, (uint8_t)PSN_PROTOCOL_VERSION);
    p = put8(p, info->fw_major);
    p = put8(p, info->fw_minor);
    p = put8(p, info->fw_patch);
    p = put32(p, info->board_id);
    p = put8(p, info->n_channels);
    p = put8(p, info->adc_bits);
    p = put16(p, info->max_rate_hz);
    p = putf32(p, info->full_scale_mv);
    p = put8(p, info->simulated ? 1u : 0u);
    p = put8(p, info->n_gains);
    for (uint8_t i = 0; i < info->n_gains; i++)
        p = putf32(p, info->gains[i]);
    return finish(out, raw, p);
}

size_t psn_encode_samples(uint8_t *out, uint32_t seq, const psn_samples_t *s)
{
    uint8_t raw[PSN_MAX_RAW];
    if (s->n < 1 || s->n > PSN_MAX_CHANNELS)
        return 0;
    for (uint8_t i = 0; i < s->n; i++) {
        if (s->channel[i] >= PSN_MAX_CHANNELS || (i > 0 && s->channel[i] <= s->channel[i - 1]) ||
            s->gain_idx[i] > 15u || s->flags[i] > 3u)
            return 0;
    }
    uint8_t *p = begin(raw, PSN_SAMPLES, seq);
    p = put32(p, s->t_us);
    p = put8(p, s->n);
    for (uint8_t i = 0; i < s->n; i++)
        p = put8(p, s->channel[i]);
    for (uint8_t i = 0; i < s->n; i++)
        p = put16(p, s->offset_us[i]);
    for (uint8_t i = 0; i < s->n; i++)
        p = put16(p, s->count[i]);
    for (uint8_t i = 0; i < s->n; i++)
        p = put8(p, (uint8_t)(s->gain_idx[i] | (s->flags[i] << 4)));
    return finish(out, raw, p);
}

size_t psn_encode_status(uint8_t *out, uint32_t seq, const psn_status_t *st)
{
    uint8_t raw[PSN_MAX_RAW];
    if (st->state > 1u)
        return 0;
    uint8_t *p = begin(raw, PSN_STATUS, seq);
    p = put64(p, st->uptime_us);
    p = put32(p, st->overruns);
    p = put32(p, st->dropped_tx);
    p = put32(p, st->rx_errors);
    p = put8(p, st->state);
    p = put16(p, st->rate_hz);
    p = put64(p, st->channel_mask);
    return finish(out, raw, p);
}

size_t psn_encode_ack(uint8_t *out, uint32_t seq, uint8_t cmd_type, uint32_t cmd_seq, uint32_t detail)
{
    uint8_t raw[PSN_MAX_RAW];
    uint8_t *p = begin(raw, PSN_ACK, seq);
    p = put8(p, cmd_type);
    p = put32(p, cmd_seq);
    p = put32(p, detail);
    return finish(out, raw, p);
}

size_t psn_encode_nack(uint8_t *out, uint32_t seq, uint8_t cmd_type, uint32_t cmd_seq, psn_error code,
                       uint32_t detail)
{
    uint8_t raw[PSN_MAX_RAW];
    if (code == PSN_OK || code > PSN_VERSION_MISMATCH)
        return 0;
    uint8_t *p = begin(raw, PSN_NACK, seq);
    p = put8(p, cmd_type);
    p = put32(p, cmd_seq);
    p = put8(p, (uint8_t)code);
    p = put32(p, detail);
    return finish(out, raw, p);
}

size_t psn_encode_log(uint8_t *out, uint32_t seq, uint8_t level, const char *text, size_t text_len)
{
    uint8_t raw[PSN_MAX_RAW];
    if (text_len > PSN_MAX_LOG_BYTES)
        return 0;
    uint8_t *p = begin(raw, PSN_LOG, seq);
    p = put8(p, level);
    if (text_len)
        memcpy(p, text, text_len);
    return finish(out, raw, p + text_len);
}

size_t psn_encode_sim_truth(uint8_t *out, uint32_t seq, const psn_sim_truth_t *t)
{
    uint8_t raw[PSN_MAX_RAW];
    uint8_t *p = begin(raw, PSN_SIM_TRUTH, seq);
    p = put32(p, t->t_us);
    p = putf64(p, t->q1);
    p = putf64(p, t->q1_dot);
    p = putf64(p, t->q2);
    p = putf64(p, t->q2_dot);
    p = putf64(p, t->lam);
    return finish(out, raw, p);
}

/* ---- receiver -------------------------------------------------------------------------- */

void psn_rx_init(psn_rx_t *rx)
{
    rx->len = 0;
    rx->overflow = 0;
    rx->foreign_ver = 0;
    rx->foreign_run = 0;
}

static psn_rx_status reject(psn_cmd_t *cmd, psn_error e, uint32_t detail)
{
    cmd->error = e;
    cmd->detail = detail;
    return PSN_RX_REJECT;
}

psn_rx_status psn_decode_command(const uint8_t *enc, size_t n, psn_cmd_t *cmd)
{
    uint8_t raw[PSN_RX_CAP];
    size_t len;
    if (psn_cobs_decode(enc, n, raw, sizeof raw, &len) != 0)
        return PSN_RX_DROP;
    if (len < PSN_HEADER_BYTES + PSN_CRC_BYTES || psn_crc16(raw, len, 0xFFFFu) != 0)
        return PSN_RX_DROP;
    memset(cmd, 0, sizeof *cmd);
    cmd->type = raw[1];
    cmd->version = raw[0];
    cmd->seq = get32(raw + 2);
    cmd->error = PSN_OK;
    const uint8_t *p = raw + PSN_HEADER_BYTES;
    size_t plen = len - PSN_HEADER_BYTES - PSN_CRC_BYTES;
    size_t want;
    int known = 1;
    switch (cmd->type) {
    case PSN_GET_INFO:
    case PSN_STOP: want = 0; break;
    case PSN_START: want = 12; break;
    case PSN_SET_GAIN: want = 2; break;
    case PSN_PING: want = 4; break;
    default: known = 0; want = 0; break;
    }
    if (raw[0] != PSN_PROTOCOL_VERSION) /* noise unless it is a well-formed command */
        return known && plen == want ? reject(cmd, PSN_VERSION_MISMATCH, PSN_PROTOCOL_VERSION)
                                     : PSN_RX_DROP;
    if (!known)
        return reject(cmd, PSN_UNKNOWN_COMMAND, 0);
    if (plen != want)
        return reject(cmd, PSN_BAD_LENGTH, (uint32_t)plen);
    switch (cmd->type) {
    case PSN_START:
        cmd->u.start.rate_hz = get16(p);
        cmd->u.start.channel_mask = get64(p + 2);
        if (p[10] > 1u)
            return reject(cmd, PSN_BAD_ARGUMENT, 10);
        cmd->u.start.auto_gain = (uint8_t)(p[10] == 0);
        cmd->u.start.fixed_gain_idx = p[11];
        break;
    case PSN_SET_GAIN:
        cmd->u.set_gain.channel = p[0];
        cmd->u.set_gain.gain_idx = p[1];
        break;
    case PSN_PING:
        cmd->u.ping.token = get32(p);
        break;
    default: break;
    }
    return PSN_RX_COMMAND;
}

psn_rx_status psn_rx_push(psn_rx_t *rx, uint8_t byte, psn_cmd_t *cmd)
{
    if (byte != 0) {
        if (rx->len >= PSN_RX_CAP)
            rx->overflow = 1; /* keep dropping until the next delimiter */
        else
            rx->buf[rx->len++] = byte;
        return PSN_RX_NONE;
    }
    size_t n = rx->len;
    uint8_t overflow = rx->overflow;
    rx->len = 0;
    rx->overflow = 0;
    if (overflow)
        return PSN_RX_DROP;
    if (n == 0)
        return PSN_RX_NONE; /* idle delimiter */
    psn_rx_status r = psn_decode_command(rx->buf, n, cmd);
    if (r == PSN_RX_REJECT && cmd->error == PSN_VERSION_MISMATCH) {
        /* A fact only after PSN_VERSION_RUN in a row of one version (PROTOCOL.md section 6). */
        if (cmd->version != rx->foreign_ver || rx->foreign_run == 0) {
            rx->foreign_ver = cmd->version;
            rx->foreign_run = 0;
        }
        if (rx->foreign_run < PSN_VERSION_RUN)
            rx->foreign_run++;
        return rx->foreign_run >= PSN_VERSION_RUN ? PSN_RX_REJECT : PSN_RX_DROP;
    }
    if (r != PSN_RX_DROP)
        rx->foreign_run = 0; /* an intact frame of this version ends the run */
    return r;
}

psn_error psn_check_start(const psn_cmd_t *cmd, uint8_t n_channels, uint8_t n_gains, uint16_t max_rate_hz)
{
    uint64_t valid = n_channels >= 64 ? ~(uint64_t)0 : (((uint64_t)1 << n_channels) - 1u);
    if (cmd->u.start.rate_hz < 1 || cmd->u.start.rate_hz > max_rate_hz)
        return PSN_BAD_ARGUMENT;
    if (cmd->u.start.channel_mask == 0 || (cmd->u.start.channel_mask & ~valid) != 0)
        return PSN_BAD_ARGUMENT;
    if (!cmd->u.start.auto_gain && cmd->u.start.fixed_gain_idx >= n_gains)
        return PSN_BAD_ARGUMENT;
    return PSN_OK;
}
