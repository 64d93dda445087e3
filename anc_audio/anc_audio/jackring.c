/* jackring: a JACK client whose process cycle only moves blocks, so that no interpreter
 * runs in JACK's realtime thread.
 *
 * Cycle c (nframes = the period P): the capture ports' buffers go into capture slot
 * c % SLOTS as one block (n_in x P floats, port-major) and a semaphore is posted; the
 * playback ports get the block that was written for cycle c (slot c % SLOTS, tagged c),
 * or silence when none was (counted in `late` from the first block written in time on: a
 * reader that starts behind, loading its code, catches up first). Python
 * reads the capture blocks in order on its own thread (jr_read waits without the GIL)
 * and writes each one's answer for a later cycle (jr_write): the timeline is fixed by
 * the cycle numbers, so a late answer is silence for its cycle, never a shift.
 *
 * One producer and one consumer per ring, C11 atomics with acquire/release; the cycle
 * takes no lock and makes no system call but sem_post. Loaded with ctypes
 * (anc_audio.jackio.Ring), built by jackio on first use: gcc -O2 -shared -fPIC -ljack.
 */
#include <jack/jack.h>
#include <semaphore.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <errno.h>

#define JR_MAX_PORTS 64

enum { ST_CYCLES, ST_XRUNS, ST_DROPPED, ST_LATE, ST_PERIOD_CHANGES, ST_CYCLE_NS_MAX,
       ST_CYCLE_NS_SUM, ST_SHUTDOWN, ST_N };

typedef struct {
    jack_client_t *client;
    int n_in, n_out, slots;
    jack_nframes_t period;
    jack_port_t *in[JR_MAX_PORTS], *out[JR_MAX_PORTS];
    float *cap, *play;            /* slots x n x period each */
    _Atomic int64_t *cap_tag;     /* the cycle each capture slot holds (-1: none) */
    _Atomic int64_t *play_tag;    /* the cycle each playback slot holds (-1: none) */
    _Atomic int64_t cycles;       /* cycles run */
    _Atomic int64_t cap_written;  /* capture blocks written (their cycle + 1) */
    _Atomic int64_t cap_read;     /* capture blocks the consumer is done with */
    _Atomic int written_any;
    _Atomic int64_t stats[ST_N];
    sem_t ready;
} jr_t;

static int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000 + t.tv_nsec;
}

static int process(jack_nframes_t nframes, void *arg) {
    jr_t *h = arg;
    int64_t t0 = now_ns();
    int64_t c = atomic_load_explicit(&h->cycles, memory_order_relaxed);
    size_t P = h->period;
    if (nframes != h->period) {
        atomic_fetch_add(&h->stats[ST_PERIOD_CHANGES], 1);
        for (int i = 0; i < h->n_out; i++)
            memset(jack_port_get_buffer(h->out[i], nframes), 0, nframes * sizeof(float));
        return 0;
    }
    int slot = (int)(c % h->slots);
    int64_t held = atomic_load_explicit(&h->cap_tag[slot], memory_order_relaxed);
    if (held >= 0 && held >= atomic_load_explicit(&h->cap_read, memory_order_acquire)) {
        atomic_fetch_add(&h->stats[ST_DROPPED], 1);  /* the slot is unread: a ring behind */
    } else {
        float *dst = h->cap + (size_t)slot * h->n_in * P;
        for (int i = 0; i < h->n_in; i++)
            memcpy(dst + i * P, jack_port_get_buffer(h->in[i], nframes), P * sizeof(float));
        atomic_store_explicit(&h->cap_tag[slot], c, memory_order_release);
        atomic_store_explicit(&h->cap_written, c + 1, memory_order_release);
        sem_post(&h->ready);
    }
    int have = atomic_load_explicit(&h->play_tag[slot], memory_order_acquire) == c;
    float *src = h->play + (size_t)slot * h->n_out * P;
    for (int i = 0; i < h->n_out; i++) {
        float *buf = jack_port_get_buffer(h->out[i], nframes);
        if (have)
            memcpy(buf, src + i * P, P * sizeof(float));
        else
            memset(buf, 0, P * sizeof(float));
    }
    if (!have && atomic_load_explicit(&h->written_any, memory_order_relaxed))
        atomic_fetch_add(&h->stats[ST_LATE], 1);
    atomic_store_explicit(&h->cycles, c + 1, memory_order_release);
    atomic_fetch_add(&h->stats[ST_CYCLES], 1);
    int64_t dt = now_ns() - t0;
    atomic_fetch_add(&h->stats[ST_CYCLE_NS_SUM], dt);
    if (dt > atomic_load(&h->stats[ST_CYCLE_NS_MAX]))
        atomic_store(&h->stats[ST_CYCLE_NS_MAX], dt);
    return 0;
}

static int xrun(void *arg) {
    jr_t *h = arg;
    atomic_fetch_add(&h->stats[ST_XRUNS], 1);
    return 0;
}

static void shutdown_cb(void *arg) {
    jr_t *h = arg;
    atomic_store(&h->stats[ST_SHUTDOWN], 1);
    sem_post(&h->ready);
}

/* libjack's messages go to stderr, except while the caller asks for quiet (a probe for a
 * server that may not be there yet). */
static _Atomic int quiet;

static void message(const char *msg) {
    if (!atomic_load(&quiet))
        fprintf(stderr, "%s\n", msg);
}

void jr_quiet(int on) {
    jack_set_error_function(message);
    jack_set_info_function(message);
    atomic_store(&quiet, on);
}

static void fail(char *err, int len, const char *what) {
    if (err && len > 0)
        snprintf(err, (size_t)len, "%s", what);
}

/* A client of the named server (never starting one) with n_in input and n_out output
 * ports named by the '\n'-separated lists; NULL with the reason in err. */
jr_t *jr_open(const char *name, const char *server, int n_in, const char *in_names,
              int n_out, const char *out_names, int slots, char *err, int errlen) {
    if (n_in < 0 || n_out < 0 || n_in > JR_MAX_PORTS || n_out > JR_MAX_PORTS || slots < 2) {
        fail(err, errlen, "bad port counts or slots");
        return NULL;
    }
    jack_status_t status;
    int opts = JackNoStartServer | (server && *server ? JackServerName : 0);
    jack_client_t *cl = server && *server ? jack_client_open(name, opts, &status, server)
                                          : jack_client_open(name, opts, &status);
    if (!cl) {
        snprintf(err, (size_t)errlen, "no server (status 0x%x)", (unsigned)status);
        return NULL;
    }
    jr_t *h = calloc(1, sizeof(jr_t));
    h->client = cl;
    h->n_in = n_in;
    h->n_out = n_out;
    h->slots = slots;
    h->period = jack_get_buffer_size(cl);
    h->cap = calloc((size_t)slots * (n_in ? n_in : 1) * h->period, sizeof(float));
    h->play = calloc((size_t)slots * (n_out ? n_out : 1) * h->period, sizeof(float));
    h->cap_tag = calloc((size_t)slots, sizeof(*h->cap_tag));
    h->play_tag = calloc((size_t)slots, sizeof(*h->play_tag));
    for (int s = 0; s < slots; s++) {
        atomic_init(&h->cap_tag[s], -1);
        atomic_init(&h->play_tag[s], -1);
    }
    sem_init(&h->ready, 0, 0);
    char *names[2] = {strdup(in_names ? in_names : ""), strdup(out_names ? out_names : "")};
    int ok = 1;
    for (int d = 0; d < 2 && ok; d++) {
        char *save = NULL, *tok = strtok_r(names[d], "\n", &save);
        int n = d ? n_out : n_in;
        for (int i = 0; i < n; i++, tok = strtok_r(NULL, "\n", &save)) {
            jack_port_t *p = tok ? jack_port_register(
                cl, tok, JACK_DEFAULT_AUDIO_TYPE, d ? JackPortIsOutput : JackPortIsInput, 0)
                : NULL;
            if (!p) {
                snprintf(err, (size_t)errlen, "cannot register port %d (%s)", i,
                         tok ? tok : "unnamed");
                ok = 0;
                break;
            }
            (d ? h->out : h->in)[i] = p;
        }
    }
    free(names[0]);
    free(names[1]);
    if (ok && (jack_set_process_callback(cl, process, h) ||
               jack_set_xrun_callback(cl, xrun, h))) {
        fail(err, errlen, "cannot set the callbacks");
        ok = 0;
    }
    if (!ok) {
        jack_client_close(cl);
        h->client = NULL;
        return h;  /* closed; the caller frees it with jr_close */
    }
    jack_on_shutdown(cl, shutdown_cb, h);
    return h;
}

int jr_ok(jr_t *h) { return h && h->client; }
int jr_activate(jr_t *h) { return jack_activate(h->client); }
int jr_rate(jr_t *h) { return (int)jack_get_sample_rate(h->client); }
int jr_period(jr_t *h) { return (int)h->period; }
float jr_cpu_load(jr_t *h) { return jack_cpu_load(h->client); }

const char *jr_port_name(jr_t *h, int output, int i) {
    return jack_port_name(output ? h->out[i] : h->in[i]);
}

int jr_connect(jr_t *h, const char *src, const char *dst) {
    int r = jack_connect(h->client, src, dst);
    return r == EEXIST ? 0 : r;
}

/* The server's audio ports, '\n'-separated, into buf; the length needed. */
int jr_ports(jr_t *h, char *buf, int len) {
    const char **ports = jack_get_ports(h->client, NULL, JACK_DEFAULT_AUDIO_TYPE, 0);
    int n = 0;
    if (len > 0)
        buf[0] = 0;
    for (int i = 0; ports && ports[i]; i++) {
        int m = (int)strlen(ports[i]) + 1;
        if (n + m < len) {
            memcpy(buf + n, ports[i], (size_t)m - 1);
            buf[n + m - 1] = '\n';
            buf[n + m] = 0;
        }
        n += m;
    }
    if (ports)
        jack_free(ports);
    return n;
}

/* The next capture block (n_in x P floats) into dst and its cycle: 1; 0 after timeout_ms
 * without one; -1 once the server has shut the client down. Cycles whose block the cycle
 * could not keep (the consumer a ring behind) are skipped: the caller sees the gap in the
 * cycle numbers. */
int jr_read(jr_t *h, float *dst, int64_t *cycle, int timeout_ms) {
    struct timespec until;
    clock_gettime(CLOCK_REALTIME, &until);
    until.tv_sec += timeout_ms / 1000;
    until.tv_nsec += (long)(timeout_ms % 1000) * 1000000;
    if (until.tv_nsec >= 1000000000) {
        until.tv_sec += 1;
        until.tv_nsec -= 1000000000;
    }
    size_t n = (size_t)h->n_in * h->period;
    for (;;) {
        int64_t r = atomic_load_explicit(&h->cap_read, memory_order_relaxed);
        while (r < atomic_load_explicit(&h->cap_written, memory_order_acquire)) {
            int slot = (int)(r % h->slots);
            if (atomic_load_explicit(&h->cap_tag[slot], memory_order_acquire) != r) {
                r++;  /* dropped by the cycle */
                continue;
            }
            memcpy(dst, h->cap + (size_t)slot * n, n * sizeof(float));
            *cycle = r;
            atomic_store_explicit(&h->cap_read, r + 1, memory_order_release);
            sem_trywait(&h->ready);  /* this block's post: the count is the blocks unread */
            return 1;
        }
        atomic_store_explicit(&h->cap_read, r, memory_order_release);
        if (atomic_load(&h->stats[ST_SHUTDOWN]))
            return -1;
        if (sem_timedwait(&h->ready, &until) && errno == ETIMEDOUT)
            return 0;
    }
}

/* The playback block (n_out x P floats) for cycle c: 0 written; 1 too late (cycle c has
 * run, or is running); 2 too early (more than the ring ahead). */
int jr_write(jr_t *h, int64_t c, const float *src) {
    int64_t now = atomic_load_explicit(&h->cycles, memory_order_acquire);
    if (c < now)
        return 1;
    if (c >= now + h->slots - 1)
        return 2;
    int slot = (int)(c % h->slots);
    size_t n = (size_t)h->n_out * h->period;
    memcpy(h->play + (size_t)slot * n, src, n * sizeof(float));
    atomic_store_explicit(&h->play_tag[slot], c, memory_order_release);
    atomic_store_explicit(&h->written_any, 1, memory_order_relaxed);  /* on time: started */
    return 0;
}

void jr_stats(jr_t *h, int64_t *out) {
    for (int i = 0; i < ST_N; i++)
        out[i] = atomic_load(&h->stats[i]);
}

void jr_close(jr_t *h) {
    if (!h)
        return;
    if (h->client) {
        jack_deactivate(h->client);
        jack_client_close(h->client);
    }
    sem_destroy(&h->ready);
    free(h->cap);
    free(h->play);
    free(h->cap_tag);
    free(h->play_tag);
    free(h);
}
