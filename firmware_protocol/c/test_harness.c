/*
 * test_harness.c - drives psn_proto.c from the Python test suite (tests/test_protocol_c.py).
 *
 * Reads one request per line on stdin, writes one answer line per request on stdout.
 * Numbers are decimal or 0x-hex; floats are given as their IEEE-754 bit patterns.
 *
 *   INFO seq fw_major fw_minor fw_patch board_id n_channels adc_bits max_rate_hz fs_f32bits
 *        simulated n_gains gain_f32bits...                      -> wire hex | ERROR
 *   SAMPLES seq t_us n channel[n] offset_us[n] count[n] gain_idx[n] flags[n] -> wire hex | ERROR
 *   STATUS seq uptime_us overruns dropped_tx rx_errors state rate_hz channel_mask
 *   ACK seq cmd_type cmd_seq detail
 *   NACK seq cmd_type cmd_seq code detail
 *   LOG seq level text_hex|-
 *   SIM_TRUTH seq t_us q1_f64bits q1_dot_f64bits q2_f64bits q2_dot_f64bits lam_f64bits
 *   DECODE wire_hex   -> per completed frame "COMMAND type seq a b c d", "REJECT type seq err detail"
 *                        or "DROP", then "END"
 *   CHECK_START wire_hex n_channels n_gains max_rate_hz -> psn_check_start's code
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "psn_proto.h"

static char *tok(void) { return strtok(NULL, " \t\r\n"); }

static unsigned long long num(void)
{
    char *t = tok();
    return t ? strtoull(t, NULL, 0) : 0ull;
}

static float f32(void)
{
    uint32_t u = (uint32_t)num();
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static double f64(void)
{
    uint64_t u = (uint64_t)num();
    double d;
    memcpy(&d, &u, sizeof d);
    return d;
}

static size_t unhex(const char *h, uint8_t *out, size_t cap)
{
    size_t n = 0;
    if (!h || strcmp(h, "-") == 0)
        return 0;
    while (h[0] && h[1] && n < cap) {
        unsigned v;
        if (sscanf(h, "%2x", &v) != 1)
            break;
        out[n++] = (uint8_t)v;
        h += 2;
    }
    return n;
}

static void print_wire(size_t n, const uint8_t *w)
{
    if (n == 0) {
        puts("ERROR");
        return;
    }
    for (size_t i = 0; i < n; i++)
        printf("%02x", w[i]);
    putchar('\n');
}

static void print_cmd(psn_rx_status r, const psn_cmd_t *c)
{
    if (r == PSN_RX_DROP) {
        puts("DROP");
    } else if (r == PSN_RX_REJECT) {
        printf("REJECT %u %lu %d %lu\n", c->type, (unsigned long)c->seq, (int)c->error,
               (unsigned long)c->detail);
    } else if (r == PSN_RX_COMMAND) {
        unsigned long long a = 0, b = 0, d = 0, e = 0;
        if (c->type == PSN_START) {
            a = c->u.start.rate_hz;
            b = c->u.start.channel_mask;
            d = c->u.start.auto_gain;
            e = c->u.start.fixed_gain_idx;
        } else if (c->type == PSN_SET_GAIN) {
            a = c->u.set_gain.channel;
            b = c->u.set_gain.gain_idx;
        } else if (c->type == PSN_PING) {
            a = c->u.ping.token;
        }
        printf("COMMAND %u %lu %llu %llu %llu %llu\n", c->type, (unsigned long)c->seq, a, b, d, e);
    }
}

int main(void)
{
    static char line[1u << 18]; /* 256 KiB: long DECODE streams */
    static uint8_t bytes[1u << 17];
    uint8_t wire[PSN_MAX_WIRE];
    while (fgets(line, sizeof line, stdin)) {
        char *cmd = strtok(line, " \t\r\n");
        if (!cmd)
            continue;
        uint32_t seq = 0;
        if (strcmp(cmd, "DECODE") != 0 && strcmp(cmd, "CHECK_START") != 0)
            seq = (uint32_t)num();
        if (strcmp(cmd, "INFO") == 0) {
            psn_info_t in;
            memset(&in, 0, sizeof in);
            in.fw_major = (uint8_t)num();
            in.fw_minor = (uint8_t)num();
            in.fw_patch = (uint8_t)num();
            in.board_id = (uint32_t)num();
            in.n_channels = (uint8_t)num();
            in.adc_bits = (uint8_t)num();
            in.max_rate_hz = (uint16_t)num();
            in.full_scale_mv = f32();
            in.simulated = (uint8_t)num();
            in.n_gains = (uint8_t)num();
            for (unsigned i = 0; i < in.n_gains && i < PSN_MAX_GAINS; i++)
                in.gains[i] = f32();
            print_wire(psn_encode_info(wire, seq, &in), wire);
        } else if (strcmp(cmd, "SAMPLES") == 0) {
            psn_samples_t s;
            memset(&s, 0, sizeof s);
            s.t_us = (uint32_t)num();
            unsigned long long n = num();
            s.n = (uint8_t)n;
            unsigned m = n > PSN_MAX_CHANNELS ? PSN_MAX_CHANNELS : (unsigned)n;
            for (unsigned i = 0; i < m; i++) s.channel[i] = (uint8_t)num();
            for (unsigned i = 0; i < m; i++) s.offset_us[i] = (uint16_t)num();
            for (unsigned i = 0; i < m; i++) s.count[i] = (uint16_t)num();
            for (unsigned i = 0; i < m; i++) s.gain_idx[i] = (uint8_t)num();
            for (unsigned i = 0; i < m; i++) s.flags[i] = (uint8_t)num();
            print_wire(psn_encode_samples(wire, seq, &s), wire);
        } else if (strcmp(cmd, "STATUS") == 0) {
            psn_status_t st;
            st.uptime_us = num();
            st.overruns = (uint32_t)num();
            st.dropped_tx = (uint32_t)num();
            st.rx_errors = (uint32_t)num();
            st.state = (uint8_t)num();
            st.rate_hz = (uint16_t)num();
            st.channel_mask = num();
            print_wire(psn_encode_status(wire, seq, &st), wire);
        } else if (strcmp(cmd, "ACK") == 0) {
            uint8_t t = (uint8_t)num();
            uint32_t cs = (uint32_t)num();
            print_wire(psn_encode_ack(wire, seq, t, cs, (uint32_t)num()), wire);
        } else if (strcmp(cmd, "NACK") == 0) {
            uint8_t t = (uint8_t)num();
            uint32_t cs = (uint32_t)num();
            psn_error code = (psn_error)num();
            print_wire(psn_encode_nack(wire, seq, t, cs, code, (uint32_t)num()), wire);
        } else if (strcmp(cmd, "LOG") == 0) {
            uint8_t level = (uint8_t)num();
            size_t n = unhex(tok(), bytes, sizeof bytes);
            print_wire(psn_encode_log(wire, seq, level, (const char *)bytes, n), wire);
        } else if (strcmp(cmd, "SIM_TRUTH") == 0) {
            psn_sim_truth_t t;
            t.t_us = (uint32_t)num();
            t.q1 = f64();
            t.q1_dot = f64();
            t.q2 = f64();
            t.q2_dot = f64();
            t.lam = f64();
            print_wire(psn_encode_sim_truth(wire, seq, &t), wire);
        } else if (strcmp(cmd, "DECODE") == 0) {
            size_t n = unhex(tok(), bytes, sizeof bytes);
            psn_rx_t rx;
            psn_cmd_t c;
            psn_rx_init(&rx);
            for (size_t i = 0; i < n; i++) {
                psn_rx_status r = psn_rx_push(&rx, bytes[i], &c);
                print_cmd(r, &c);
            }
            puts("END");
        } else if (strcmp(cmd, "CHECK_START") == 0) {
            size_t n = unhex(tok(), bytes, sizeof bytes);
            uint8_t nch = (uint8_t)num();
            uint8_t ng = (uint8_t)num();
            uint16_t rate = (uint16_t)num();
            psn_cmd_t c;
            psn_rx_status r = n ? psn_decode_command(bytes, n - 1, &c) : PSN_RX_DROP;
            if (r != PSN_RX_COMMAND || c.type != PSN_START)
                puts("NOT_START");
            else
                printf("%d\n", (int)psn_check_start(&c, nch, ng, rate));
        } else {
            puts("UNKNOWN_REQUEST");
        }
        fflush(stdout);
    }
    return 0;
}
