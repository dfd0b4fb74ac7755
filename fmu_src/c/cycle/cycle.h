/* The smc-dbc controller's cycle in C: receive-decode-law-encode in one call per cycle
 * (bridge/protocols/smc_dbc/cycle_kernel.py fills this struct and calls it).
 *
 * What it does, exactly as the Python path does it (bridge/can/frame_codec.py, bridge/can/e2e.py,
 * bridge/protocols/smc_dbc/link.py), on the raw datagrams of the embedded unix bus
 * (bridge/can/unix_bus.py: a Linux struct canfd_frame then the sender's stamp, node id and
 * sequence number, up to 8 in one datagram):
 *   - a datagram is taken only when every frame in it is the measurement PDU's (its classic
 *     extension, then its head: the head last), from the plant's node, in sequence, with a good
 *     E2E profile-5 CRC, every value inside its DBC range and a counter the receiver accepts
 *     (lockstep: the next cycle's; realtime: one after the last); anything else -- a status
 *     frame, a gap, a rejected frame -- is left to the Python path untouched (CYC_SLOW), which
 *     counts it; the mirrored receiver state (last counter, CRC history, the extension held,
 *     the last sequence number) is copied back and forth around it;
 *   - decode: shifts, masks, sign extension, raw * scale + offset (the same doubles);
 *   - the law: the SmcController model of law.c (side.c's ctl_* API, as the compiled loop);
 *   - encode: clamp to the DBC [min, max] (non-finite: 0; each clamp counted), round half to
 *     even of (v - offset) / scale, the counter k mod 256 and the CRC, into tx. */
#ifndef SMC_CYCLE_H
#define SMC_CYCLE_H

#include <stdint.h>

#define CYC_MAX_SIGNALS 16
#define CYC_MAX_IO 16
#define CYC_DATAGRAM 88          /* struct canfd_frame (72) + stamp (8) + node id + sequence */
#define CYC_MAX_FRAMES 8

/* The return codes of cycReceive besides k >= 0 (a measurement taken). */
#define CYC_NONE (-1)            /* taken, no measurement yet (an extension frame held) */
#define CYC_SLOW (-2)            /* not taken: the Python path handles the datagram */
#define CYC_LAW_FAILED (-3)      /* the law refused a step (ctl_message says why) */
#define CYC_TIMEOUT (-4)         /* cycWait: nothing within the timeout */
#define CYC_RECV_FAILED (-5)     /* cycWait: the wait or the receive failed (errno in c->error) */

/* One little-endian integer payload signal (frame_codec.SignalCodec). */
typedef struct {
    int32_t start, length, is_signed, identity;   /* identity: scale 1, offset 0 */
    double scale, offset, minimum, maximum;
} CycSignal;

typedef struct {
    uint32_t frame_id;
    int32_t length;                /* payload bytes */
    int32_t n;                     /* payload signals (the E2E header excluded) */
    int32_t has_header;
    CycSignal sig[CYC_MAX_SIGNALS];
} CycFrame;

typedef struct {
    /* ---- set up once (cycle_kernel.py) ---- */
    CycFrame ext, head, cmd;       /* ext.length 0: the PDU has no extension (FD) */
    int32_t realtime;
    int32_t cmd_fd, cmd_brs;
    double period;                 /* [s]: t_k = k * period */
    void *law;                     /* ctl_create's instance */
    int32_t n_in, n_out, n_cmd;    /* law inputs; outputs (commands first, then signals) */
    uint32_t in_vr[CYC_MAX_IO], out_vr[CYC_MAX_IO];
    int32_t in_src[CYC_MAX_IO];    /* per law input: index into values[] (decoded signals) */
    int32_t cmd_src[CYC_MAX_SIGNALS];   /* per command frame signal: law output index, -1: 0.0 */
    int32_t n_row;                 /* row: k, t, then values[row_src[i]] */
    int32_t row_src[2 * CYC_MAX_IO + 2];
    /* ---- mirrored with the Python path's state ---- */
    int64_t last_k;                /* the last cycle received (-1: none) */
    int32_t e2e_last;              /* the head's last accepted counter (-1: none) */
    int32_t crc_now[256], crc_before[256];   /* E2EReceiver's CRC history of the head */
    uint8_t ext_data[64];
    int32_t ext_fresh;
    int32_t origin_known;
    uint32_t origin, seq_last;     /* the plant's node id, its last sequence number */
    int32_t serving;               /* 1: step the law and encode at once on a measurement */
    /* ---- results ---- */
    int64_t k;                     /* the cycle of the last measurement taken */
    double values[2 * CYC_MAX_SIGNALS + CYC_MAX_IO];  /* ext signals, head signals, law outputs */
    double row[2 * CYC_MAX_IO + 2];
    int64_t clamps[CYC_MAX_SIGNALS];   /* per command signal */
    uint8_t tx[CYC_DATAGRAM];      /* the command's datagram (trailer written by the bus) */
    uint8_t rx[CYC_MAX_FRAMES * CYC_DATAGRAM + 1];
    int64_t rx_size;               /* cycWait: the bytes of the datagram in rx */
    int32_t error;                 /* cycWait: errno of CYC_RECV_FAILED */
} Cyc;

/* Take the datagram of `size` bytes in c->rx (module text); k >= 0 or a CYC_ code. */
long cycReceive(Cyc *c, long size);
/* Wait up to timeout_s [s] (0: do not wait) for a datagram on the socket fd, receive it into
 * c->rx (c->rx_size) and take it (cycReceive); CYC_TIMEOUT, CYC_RECV_FAILED.  The wait is
 * ppoll's (nanoseconds: a socket timeout's poll would round up to whole milliseconds). */
long cycWait(Cyc *c, int fd, double timeout_s);
/* The law's step for cycle c->k on c->values, the command into c->tx, the row: 0, or
 * CYC_LAW_FAILED. */
long cycServe(Cyc *c);
/* The command of c->k from the law's outputs in c->values (cycServe's encode). */
void cycEncode(Cyc *c);
/* CRC-16/CCITT-FALSE of binascii.crc_hqx, for the contract test. */
unsigned cycCrc(const uint8_t *data, long n, unsigned crc);
long cycSize(void);

#endif
