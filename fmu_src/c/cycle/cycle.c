/* The smc-dbc controller's compiled cycle (cycle.h): the Python path's codec, E2E receiver and
 * law, one call per cycle.  Each function names the Python it mirrors; every double is
 * computed by the same expression in the same order (built with -ffp-contract=off: no fused
 * multiply-add where Python rounds twice). */
#define _GNU_SOURCE   /* ppoll */
#include <errno.h>
#include <math.h>
#include <poll.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include "cycle.h"

#define CYC_API __attribute__((visibility("default")))
#define CAN_EFF_FLAG 0x80000000u
#define CAN_RTR_FLAG 0x40000000u
#define CAN_ERR_FLAG 0x20000000u
#define CANFD_BRS 0x01
#define CANFD_FDF 0x04
#define COUNTER_BYTE 2
#define OUT0 (2 * CYC_MAX_SIGNALS)   /* values[]: the law's outputs start here */

/* side.c's controller API (the SmcController model linked in as the ctl side). */
void *ctl_create(const unsigned int *vr, size_t n, const double *values, int *status);
int ctl_set(void *h, const unsigned int *vr, size_t n, const double *values);
int ctl_get(void *h, const unsigned int *vr, size_t n, double *values);
int ctl_step(void *h, double t, double dt);
void ctl_move_to(void *h, double t);   /* law_clock.c */
enum { ST_WARNING = 1 };

/* ---- CRC-16/CCITT-FALSE (binascii.crc_hqx), E2E profile 5 (bridge/can/e2e.py) ---------- */

static uint16_t crcTable[256];

static void crcInit(void) {
    for (unsigned i = 0; i < 256; i++) {
        unsigned crc = i << 8;
        for (int b = 0; b < 8; b++) crc = crc & 0x8000 ? (crc << 1) ^ 0x1021 : crc << 1;
        crcTable[i] = (uint16_t)crc;
    }
}

CYC_API unsigned cycCrc(const uint8_t *data, long n, unsigned crc) {
    if (crcTable[1] == 0) crcInit();
    for (long i = 0; i < n; i++) crc = ((crc << 8) ^ crcTable[((crc >> 8) ^ data[i]) & 0xFF]) & 0xFFFF;
    return crc;
}

/* FrameCodec.crc_ok / write: bytes 2.., then the extension's bytes, then the data ID. */
static unsigned pduCrc(const CycFrame *f, const uint8_t *data, const uint8_t *ext, long ext_len) {
    uint8_t id[2] = {(uint8_t)(f->frame_id & 0xFF), (uint8_t)((f->frame_id >> 8) & 0xFF)};
    unsigned crc = cycCrc(data + COUNTER_BYTE, f->length - COUNTER_BYTE, 0xFFFF);
    crc = cycCrc(ext, ext_len, crc);
    return cycCrc(id, 2, crc);
}

/* ---- bits (FrameCodec._unpack, raw_payload) ------------------------------------------- */

static uint64_t mask(int len) { return len >= 64 ? ~0ull : (1ull << len) - 1; }

static uint64_t getBits(const uint8_t *d, int start, int len) {
    unsigned __int128 acc = 0;
    for (int b = (start + len - 1) >> 3; b >= start >> 3; b--) acc = (acc << 8) | d[b];
    return (uint64_t)(acc >> (start & 7)) & mask(len);
}

static void putBits(uint8_t *d, int start, int len, uint64_t raw) {
    unsigned __int128 acc = (unsigned __int128)(raw & mask(len)) << (start & 7);
    for (int b = start >> 3; b <= (start + len - 1) >> 3; b++, acc >>= 8) d[b] |= (uint8_t)acc;
}

/* raw & mask, sign extension, raw * scale + offset (identity: the integer itself). */
static double decodeSignal(const CycSignal *s, const uint8_t *d) {
    uint64_t raw = getBits(d, s->start, s->length);
    int64_t v = (int64_t)raw;
    if (s->is_signed && (raw >> (s->length - 1)) & 1) v -= (int64_t)1 << s->length;
    return s->identity ? (double)v : (double)v * s->scale + s->offset;
}

/* Every payload value of d inside [min, max] (NaN fails): FrameCodec.out_of_range is None. */
static int inRange(const CycFrame *f, const uint8_t *d) {
    for (int i = 0; i < f->n; i++) {
        double v = decodeSignal(&f->sig[i], d);
        if (!(f->sig[i].minimum <= v && v <= f->sig[i].maximum)) return 0;
    }
    return 1;
}

static void decodeFrame(const CycFrame *f, const uint8_t *d, double *out) {
    for (int i = 0; i < f->n; i++) out[i] = decodeSignal(&f->sig[i], d);
}

/* ---- the receiver's verdict (E2EReceiver.judge, bridge/core/cycle.py): accept only ------ */

static int accepts(const Cyc *c, int counter) {
    if (c->last_k < 0 || c->e2e_last < 0) return 0;
    if (!c->realtime)   /* lockstep_expected + sequence_verdict without a re-synchronisation */
        return c->e2e_last == (int)(c->last_k & 0xFF) && counter == (int)((c->last_k + 1) & 0xFF);
    /* window_verdict with newest = counter: after the last, not repeated, not stale */
    return counter != c->e2e_last && ((c->e2e_last - counter) & 0xFF) >= 128;
}

/* ---- one datagram (unix_bus.py DATAGRAM frames) ---------------------------------------- */

typedef struct {
    uint32_t can_id, origin, seq;
    int len;
    const uint8_t *data;
} RxFrame;

static RxFrame frameAt(const uint8_t *p) {
    RxFrame f;
    memcpy(&f.can_id, p, 4);
    f.len = p[4];
    f.data = p + 8;
    memcpy(&f.origin, p + 80, 4);
    memcpy(&f.seq, p + 84, 4);
    return f;
}

/* Check the whole datagram first (nothing changes unless all of it is taken). */
static int takeable(const Cyc *c, const RxFrame *fr, int n) {
    const uint8_t *ext = c->ext_fresh ? c->ext_data : NULL;
    for (int i = 0; i < n; i++) {
        const RxFrame *f = &fr[i];
        if (!c->origin_known || f->origin != c->origin || f->seq != (uint32_t)(c->seq_last + 1 + i) ||
            f->can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG))
            return 0;
        if (c->ext.length && f->can_id == c->ext.frame_id && f->len == c->ext.length) {
            ext = f->data;
            continue;
        }
        if (f->can_id != c->head.frame_id || f->len != c->head.length || i != n - 1) return 0;
        if (c->ext.length && ext == NULL) return 0;   /* incomplete: the Python path counts it */
        unsigned crc = f->data[0] | f->data[1] << 8;
        if (crc != pduCrc(&c->head, f->data, ext, c->ext.length)) return 0;
        if ((c->ext.length && !inRange(&c->ext, ext)) || !inRange(&c->head, f->data)) return 0;
        if (!accepts(c, f->data[COUNTER_BYTE])) return 0;
    }
    return 1;
}

CYC_API long cycReceive(Cyc *c, long size) {
    RxFrame fr[CYC_MAX_FRAMES];
    long n = size / CYC_DATAGRAM;
    if (size % CYC_DATAGRAM || n < 1 || n > CYC_MAX_FRAMES) return CYC_SLOW;
    for (long i = 0; i < n; i++) fr[i] = frameAt(c->rx + i * CYC_DATAGRAM);
    if (!takeable(c, fr, (int)n)) return CYC_SLOW;
    c->seq_last += (uint32_t)n;
    const RxFrame *last = &fr[n - 1];
    for (long i = 0; i < n; i++)
        if (c->ext.length && fr[i].can_id == c->ext.frame_id) {   /* Codec._keep_extension */
            memcpy(c->ext_data, fr[i].data, (size_t)c->ext.length);
            c->ext_fresh = 1;
        }
    if (last->can_id != c->head.frame_id) return CYC_NONE;
    int counter = last->data[COUNTER_BYTE];
    c->crc_before[counter] = c->crc_now[counter];   /* E2EReceiver._remember */
    c->crc_now[counter] = last->data[0] | last->data[1] << 8;
    c->e2e_last = counter;
    c->ext_fresh = 0;
    if (c->ext.length) decodeFrame(&c->ext, c->ext_data, c->values);
    decodeFrame(&c->head, last->data, c->values + c->ext.n);
    c->k = c->last_k + 1 + (((counter - c->last_k - 1) % 256) + 256) % 256;   /* unwrap_next */
    c->last_k = c->k;
    if (c->serving && cycServe(c) != 0) return CYC_LAW_FAILED;
    return (long)c->k;
}

CYC_API long cycWait(Cyc *c, int fd, double timeout_s) {
    struct pollfd p = {fd, POLLIN, 0};
    if (timeout_s > 0.0) {
        struct timespec ts;
        ts.tv_sec = (time_t)timeout_s;
        ts.tv_nsec = (long)((timeout_s - (double)ts.tv_sec) * 1e9);
        int n = ppoll(&p, 1, &ts, NULL);
        if (n < 0 && errno != EINTR) { c->error = errno; return CYC_RECV_FAILED; }
        if (n <= 0) return CYC_TIMEOUT;
    }
    ssize_t size = recv(fd, c->rx, sizeof c->rx, MSG_DONTWAIT);
    if (size < 0) {
        if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) return CYC_TIMEOUT;
        c->error = errno;
        return CYC_RECV_FAILED;
    }
    c->rx_size = size;
    return cycReceive(c, (long)size);
}

/* ---- the law and the command ----------------------------------------------------------- */

/* FrameCodec.raw_payload + write of the command frame, counter k mod 256, from the law's
 * outputs in values[OUT0..] (exported for the contract test). */
CYC_API void cycEncode(Cyc *c) {
    const CycFrame *f = &c->cmd;
    uint8_t *d = c->tx + 8;
    uint32_t id = f->frame_id;
    memset(c->tx, 0, 72);
    memcpy(c->tx, &id, 4);
    c->tx[4] = (uint8_t)f->length;
    c->tx[5] = (uint8_t)((c->cmd_fd ? CANFD_FDF : 0) | (c->cmd_brs ? CANFD_BRS : 0));
    for (int i = 0; i < f->n; i++) {
        const CycSignal *s = &f->sig[i];
        double v = c->cmd_src[i] >= 0 ? c->values[OUT0 + c->cmd_src[i]] : 0.0, clamped;
        if (s->minimum <= v && v <= s->maximum) {
            clamped = v;
        } else {
            clamped = isfinite(v) ? (v < s->minimum ? s->minimum : s->maximum) : 0.0;
            c->clamps[i]++;
        }
        int64_t raw = s->identity ? (int64_t)clamped : (int64_t)nearbyint((clamped - s->offset) / s->scale);
        putBits(d, s->start, s->length, (uint64_t)raw);
    }
    if (f->has_header) {
        d[COUNTER_BYTE] = (uint8_t)(c->k & 0xFF);
        unsigned crc = pduCrc(f, d, NULL, 0);
        d[0] = (uint8_t)(crc & 0xFF);
        d[1] = (uint8_t)(crc >> 8);
    }
}

CYC_API long cycServe(Cyc *c) {
    double in[CYC_MAX_IO];
    double t = 0.0 + (double)c->k * c->period;   /* cycle_time_s */
    for (int i = 0; i < c->n_in; i++) in[i] = c->values[c->in_src[i]];
    ctl_move_to(c->law, t);   /* after skipped cycles (realtime): the law is stepped at t_k */
    if (ctl_set(c->law, c->in_vr, (size_t)c->n_in, in) > ST_WARNING ||
        ctl_step(c->law, t, c->period) > ST_WARNING ||
        ctl_get(c->law, c->out_vr, (size_t)c->n_out, c->values + OUT0) > ST_WARNING)
        return CYC_LAW_FAILED;
    cycEncode(c);
    c->row[0] = (double)c->k;
    c->row[1] = t;
    for (int i = 0; i < c->n_row; i++) c->row[2 + i] = c->values[c->row_src[i]];
    return 0;
}

CYC_API long cycSize(void) { return (long)sizeof(Cyc); }
