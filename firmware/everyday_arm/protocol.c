/*
 * protocol.c - framing, message handling and the safety state machine of the EverydayArm
 * firmware (see protocol.h).  Pure C99: no Arduino headers, no clock, no I/O, so the host's gcc
 * builds it for the pytest suite exactly as avr-gcc builds it for the Uno.  Nothing here may
 * move an output except a frame that passed its CRC, the slew step, or a timeout that relaxes.
 * Only a well-formed frame of a known type (CRC, type and length all right) is a sign of life for
 * the hold/relax timers; outputs never move faster than the slew limit, also when limits narrow.
 */
#include "protocol.h"

#include <string.h>

#define REPLY_MAX 40 /* largest acknowledgement payload (STATUS) plus margin */

uint16_t evla_crc16(const uint8_t *data, size_t len, uint16_t crc)
{
    /* CRC-16/CCITT-FALSE: poly 0x1021, MSB first, no reflection, no final xor. */
    while (len--) {
        crc ^= (uint16_t)(*data++) << 8;
        for (uint8_t bit = 0; bit < 8; bit++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t evla_cobs_encode(const uint8_t *in, size_t len, uint8_t *out)
{
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            code++;
            if (code == 0xFF && i + 1 < len) { /* full block: 254 bytes, no implied zero */
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int evla_cobs_decode(const uint8_t *in, size_t len, uint8_t *out)
{
    /* In place is safe: the write index never passes the read index. */
    size_t i = 0, o = 0;
    while (i < len) {
        uint8_t code = in[i++];
        if (code == 0 || i + code - 1 > len)
            return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (in[i] == 0)
                return -1;
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < len)
            out[o++] = 0;
    }
    return (int)o;
}

uint8_t evla_prescale_for(uint32_t osc_hz)
{
    uint32_t per = 4096ul * EVLA_PWM_HZ;
    uint32_t p = (osc_hz + per / 2) / per; /* round(osc / (4096 f)) */
    if (p < 4)
        p = 4; /* the PCA9685 forces prescale >= 3 */
    if (p > 256)
        p = 256;
    return (uint8_t)(p - 1);
}

uint16_t evla_us_to_counts(uint16_t us, uint32_t osc_hz, uint8_t prescale)
{
    /* counts = us * osc / ((prescale + 1) * 1e6), in 32 bits: osc is used to 100 Hz. */
    if (us > EVLA_HARD_MAX_US)
        us = EVLA_HARD_MAX_US;
    if (osc_hz > EVLA_MAX_OSC_HZ)
        osc_hz = EVLA_MAX_OSC_HZ;
    uint32_t num = (uint32_t)us * (osc_hz / 100u);
    uint32_t den = ((uint32_t)prescale + 1u) * 10000u;
    uint32_t counts = (num + den / 2u) / den;
    return counts > 4095u ? 4095u : (uint16_t)counts;
}

static uint16_t rd16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

static uint8_t *wr16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}

static uint16_t clamp16(uint16_t v, uint16_t lo, uint16_t hi) { return v < lo ? lo : (v > hi ? hi : v); }

void evla_init(evla_core *c, uint32_t now_ms)
{
    memset(c, 0, sizeof(*c));
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++) {
        c->min_us[ch] = EVLA_DEFAULT_MIN_US;
        c->max_us[ch] = EVLA_DEFAULT_MAX_US;
        c->slew_us[ch] = EVLA_DEFAULT_SLEW_US;
    }
    c->osc_hz = EVLA_DEFAULT_OSC_HZ;
    c->prescale = evla_prescale_for(c->osc_hz);
    c->boot_ms = c->last_valid_ms = c->last_tick_ms = now_ms;
    c->dirty = 1; /* write all-off at the first update */
}

static void queue_frame(evla_core *c, uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t n)
{
    uint8_t raw[REPLY_MAX + 4];
    if (n > REPLY_MAX)
        return;
    raw[0] = type;
    raw[1] = seq;
    memcpy(raw + 2, payload, n);
    uint16_t crc = evla_crc16(raw, (size_t)n + 2, 0xFFFF);
    wr16(raw + n + 2, crc);
    size_t need = (size_t)n + 4 + 1 + 1; /* + COBS code byte + delimiter (frames < 254 bytes) */
    if (c->tx_len + need > EVLA_TX_MAX) {
        c->tx_overflows++;
        return;
    }
    c->tx_len = (uint8_t)(c->tx_len + evla_cobs_encode(raw, (size_t)n + 4, c->tx_buf + c->tx_len));
    c->tx_buf[c->tx_len++] = 0;
}

static void ack(evla_core *c, uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t n)
{
    queue_frame(c, (uint8_t)(EVLA_ACK_FLAG | type), seq, payload, n);
}

static void ack_status(evla_core *c, uint8_t type, uint8_t seq, uint8_t status)
{
    ack(c, type, seq, &status, 1);
}

void evla_announce_boot(evla_core *c)
{
    uint8_t p[2] = {EVLA_PROTOCOL_VERSION, c->reset_cause};
    queue_frame(c, EVLA_MSG_BOOT, 0, p, 2);
}

uint8_t evla_energized_mask(const evla_core *c)
{
    uint8_t m = 0;
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++)
        if (c->output_us[ch])
            m |= (uint8_t)(1u << ch);
    return m;
}

static uint8_t any_commanded(const evla_core *c)
{
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++)
        if (c->output_us[ch] || c->target_us[ch])
            return 1;
    return 0;
}

uint8_t evla_mode(const evla_core *c, uint32_t now_ms)
{
    if (!any_commanded(c))
        return EVLA_MODE_RELAXED;
    return (uint32_t)(now_ms - c->last_valid_ms) >= EVLA_HOLD_MS ? EVLA_MODE_HOLDING : EVLA_MODE_ACTIVE;
}

static void relax(evla_core *c, uint8_t mask)
{
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++)
        if (mask & (1u << ch)) {
            c->target_us[ch] = 0;
            c->output_us[ch] = 0;
        }
    c->dirty = 1;
}

/* Clamp every target into the limits; returns the mask of targets that moved.  Outputs are left
 * where they are: the slew step brings them into the new range at the slew limit (a jump of,
 * say, 2400 -> 1200 us in one tick would slam the servo). */
static uint8_t reclamp(evla_core *c)
{
    uint8_t mask = 0;
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++) {
        if (c->target_us[ch]) {
            uint16_t t = clamp16(c->target_us[ch], c->min_us[ch], c->max_us[ch]);
            if (t != c->target_us[ch])
                mask |= (uint8_t)(1u << ch);
            c->target_us[ch] = t;
        }
    }
    return mask;
}

static void on_set_targets(evla_core *c, uint8_t seq, const uint8_t *p)
{
    uint8_t mask = 0;
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++) {
        uint16_t v = rd16(p + 2 * ch);
        if (v == 0) {
            c->target_us[ch] = 0;
            continue;
        }
        uint16_t t = clamp16(v, c->min_us[ch], c->max_us[ch]);
        if (t != v)
            mask |= (uint8_t)(1u << ch);
        c->target_us[ch] = t;
    }
    uint8_t r[2] = {mask ? EVLA_CLAMPED : EVLA_OK, mask};
    ack(c, EVLA_MSG_SET_TARGETS, seq, r, 2);
}

static void on_set_limits(evla_core *c, uint8_t seq, const uint8_t *p)
{
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++) { /* validate all before applying any */
        uint16_t lo = rd16(p + 6 * ch), hi = rd16(p + 6 * ch + 2), slew = rd16(p + 6 * ch + 4);
        if (lo < EVLA_HARD_MIN_US || hi > EVLA_HARD_MAX_US || lo > hi || slew == 0) {
            uint8_t r[2] = {EVLA_BAD_VALUE, ch};
            ack(c, EVLA_MSG_SET_LIMITS, seq, r, 2);
            return;
        }
    }
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++) {
        c->min_us[ch] = rd16(p + 6 * ch);
        c->max_us[ch] = rd16(p + 6 * ch + 2);
        c->slew_us[ch] = rd16(p + 6 * ch + 4);
    }
    uint8_t mask = reclamp(c);
    uint8_t r[2] = {mask ? EVLA_CLAMPED : EVLA_OK, mask};
    ack(c, EVLA_MSG_SET_LIMITS, seq, r, 2);
}

static void on_status(evla_core *c, uint8_t seq, uint32_t now_ms, uint32_t prev_valid_ms)
{
    uint8_t r[36], *w = r;
    uint32_t up = now_ms - c->boot_ms, age = now_ms - prev_valid_ms; /* gap before this request */
    *w++ = EVLA_OK;
    *w++ = evla_mode(c, now_ms);
    *w++ = evla_energized_mask(c);
    *w++ = c->flags;
    w = wr16(wr16(w, (uint16_t)up), (uint16_t)(up >> 16));
    w = wr16(w, age > 0xFFFFu ? 0xFFFFu : (uint16_t)age);
    w = wr16(w, c->rx_frames);
    w = wr16(w, c->crc_errors);
    w = wr16(w, c->dropped);
    w = wr16(w, c->i2c_errors);
    w = wr16(w, c->tx_overflows);
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++)
        w = wr16(w, c->output_us[ch]);
    *w++ = c->reset_cause;
    ack(c, EVLA_MSG_STATUS, seq, r, (uint8_t)(w - r));
}

/* A well-formed frame of a known type arrived: the host is alive (feeds the hold/relax timers). */
static void alive(evla_core *c, uint32_t now_ms)
{
    c->rx_frames++;
    c->last_valid_ms = now_ms;
    c->held = 0;
}

static void handle_frame(evla_core *c, uint32_t now_ms)
{
    uint8_t *f = c->rx_buf;
    int n = evla_cobs_decode(f, c->rx_len, f);
    if (n < 4) { /* malformed COBS or too short for type, seq and CRC: not a message */
        c->dropped++;
        return;
    }
    uint8_t type = f[0], seq = f[1], plen = (uint8_t)(n - 4);
    const uint8_t *p = f + 2;
    if (type & EVLA_ACK_FLAG) { /* never answer acknowledgements (a looped-back line would echo) */
        c->dropped++;
        return;
    }
    if (evla_crc16(f, (size_t)n - 2, 0xFFFF) != rd16(f + n - 2)) {
        c->crc_errors++;
        ack_status(c, type, seq, EVLA_CRC_ERROR);
        return;
    }
    uint32_t prev_valid_ms = c->last_valid_ms;
    switch (type) {
    case EVLA_MSG_SET_TARGETS:
        if (plen != 2 * EVLA_CHANNELS)
            break;
        alive(c, now_ms);
        on_set_targets(c, seq, p);
        return;
    case EVLA_MSG_PING:
        if (plen != 0)
            break;
        alive(c, now_ms);
        {
            uint8_t r[8] = {EVLA_OK, EVLA_PROTOCOL_VERSION, EVLA_CHANNELS, EVLA_TICK_MS};
            wr16(wr16(r + 4, EVLA_HOLD_MS), EVLA_RELAX_MS);
            ack(c, type, seq, r, 8);
        }
        return;
    case EVLA_MSG_RELAX:
        if (plen > 1)
            break;
        alive(c, now_ms);
        relax(c, plen ? (uint8_t)(p[0] & 0x7F) : 0x7F);
        ack_status(c, type, seq, EVLA_OK);
        return;
    case EVLA_MSG_STATUS:
        if (plen != 0)
            break;
        alive(c, now_ms);
        on_status(c, seq, now_ms, prev_valid_ms);
        return;
    case EVLA_MSG_SET_LIMITS:
        if (plen != 6 * EVLA_CHANNELS)
            break;
        alive(c, now_ms);
        on_set_limits(c, seq, p);
        return;
    case EVLA_MSG_SET_OSC:
        if (plen != 4)
            break;
        alive(c, now_ms);
        {
            uint32_t osc = rd16(p) | ((uint32_t)rd16(p + 2) << 16);
            if (osc < EVLA_MIN_OSC_HZ || osc > EVLA_MAX_OSC_HZ) {
                ack_status(c, type, seq, EVLA_BAD_VALUE);
                return;
            }
            c->osc_hz = osc;
            c->prescale = evla_prescale_for(osc);
            c->pca_reinit = 1;
            uint8_t r[2] = {EVLA_OK, c->prescale};
            ack(c, type, seq, r, 2);
        }
        return;
    default:
        ack_status(c, type, seq, EVLA_UNKNOWN_TYPE);
        return;
    }
    ack_status(c, type, seq, EVLA_BAD_LENGTH);
}

void evla_feed(evla_core *c, uint8_t byte, uint32_t now_ms)
{
    if (byte != 0) {
        if (c->rx_len < EVLA_RX_MAX)
            c->rx_buf[c->rx_len++] = byte;
        else
            c->rx_overflow = 1;
        return;
    }
    if (c->rx_overflow)
        c->dropped++;
    else if (c->rx_len)
        handle_frame(c, now_ms);
    c->rx_len = 0; /* an empty frame (0x00 0x00) is a resynchronisation marker, not an error */
    c->rx_overflow = 0;
}

static void slew_step(evla_core *c)
{
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++) {
        uint16_t t = c->target_us[ch], o = c->output_us[ch];
        if (t == 0) {
            c->output_us[ch] = 0;
            continue;
        }
        if (o == 0) /* energising: resume from the last pulse sent (then slew, even into narrower
                     * limits: it is inside the hard bounds); the first since boot jumps */
            o = c->last_us[ch] ? c->last_us[ch] : t;
        uint16_t s = c->slew_us[ch];
        if (t > o)
            o = (uint16_t)(t - o > s ? o + s : t);
        else
            o = (uint16_t)(o - t > s ? o - s : t);
        c->output_us[ch] = c->last_us[ch] = o;
    }
}

uint8_t evla_update(evla_core *c, uint32_t now_ms)
{
    if (any_commanded(c)) {
        uint32_t age = now_ms - c->last_valid_ms;
        if (age >= EVLA_RELAX_MS) {
            relax(c, 0x7F);
        } else if (age >= EVLA_HOLD_MS && !c->held) {
            /* Freeze where the outputs are; one still slewing into narrowed limits (SET_LIMITS)
             * goes on to their nearest edge at the slew limit rather than stopping outside them. */
            for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++) {
                uint16_t o = c->output_us[ch];
                c->target_us[ch] = o ? clamp16(o, c->min_us[ch], c->max_us[ch]) : 0;
            }
            c->held = 1;
        }
    }
    uint8_t write = c->dirty;
    c->dirty = 0;
    uint32_t elapsed = now_ms - c->last_tick_ms;
    if (elapsed >= EVLA_TICK_MS) {
        /* A late loop takes one step, not a burst: the slew limit holds per step and per time. */
        c->last_tick_ms = elapsed >= 2 * EVLA_TICK_MS ? now_ms : c->last_tick_ms + EVLA_TICK_MS;
        slew_step(c);
        write = 1;
    }
    return write;
}

size_t evla_take_tx(evla_core *c, uint8_t *out, size_t max)
{
    size_t n = c->tx_len < max ? c->tx_len : max;
    memcpy(out, c->tx_buf, n);
    memmove(c->tx_buf, c->tx_buf + n, c->tx_len - n);
    c->tx_len = (uint8_t)(c->tx_len - n);
    return n;
}

void evla_pca_frame(const evla_core *c, uint8_t out[EVLA_PCA_FRAME_LEN])
{
    out[0] = EVLA_PCA_LED0_ON_L;
    for (uint8_t ch = 0; ch < EVLA_CHANNELS; ch++) {
        uint8_t *w = out + 1 + 4 * ch;
        w[0] = w[1] = 0; /* ON at count 0 */
        if (c->output_us[ch] == 0) {
            w[2] = 0;
            w[3] = EVLA_PCA_FULL_OFF;
        } else {
            uint16_t n = evla_us_to_counts(c->output_us[ch], c->osc_hz, c->prescale);
            w[2] = (uint8_t)n;
            w[3] = (uint8_t)((n >> 8) & 0x0F);
        }
    }
}

void evla_note_i2c(evla_core *c, uint8_t err)
{
    if (err == 0) {
        c->flags |= EVLA_FLAG_PCA_OK;
        return;
    }
    c->flags &= (uint8_t)~EVLA_FLAG_PCA_OK;
    if (err == 5)
        c->flags |= EVLA_FLAG_I2C_TIMEOUT;
    c->i2c_errors++;
    c->pca_reinit = 1; /* the chip may have reset or missed writes: run the start sequence again */
}

size_t evla_core_size(void) { return sizeof(evla_core); }
