/* A wall-clock step for the clock-step test (tests/test_clock_step.py): an
 * LD_PRELOAD shim that adds an offset, read once a second from the file named by
 * ROWPILOT_WALL_OFFSET_FILE (seconds, e.g. "3600" or "-1"), to CLOCK_REALTIME,
 * gettimeofday() and time(), and leaves CLOCK_MONOTONIC alone: what an NTP or
 * GNSS time step does to a running machine. (Debian's libfaketime 0.9.10 breaks
 * clock_nanosleep when told not to fake the monotonic clock: Python's time.sleep
 * then fails with EINVAL.) */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/time.h>
#include <time.h>

static int (*real_clock_gettime)(clockid_t, struct timespec *);
static volatile long long offset_ns;
static volatile time_t read_at = -1;

static void refresh(void) {
    struct timespec mono;
    const char *path = getenv("ROWPILOT_WALL_OFFSET_FILE");
    if (path == NULL || real_clock_gettime(CLOCK_MONOTONIC, &mono) != 0 || mono.tv_sec == read_at)
        return;
    read_at = mono.tv_sec;
    FILE *f = fopen(path, "r");
    if (f == NULL)
        return;
    double seconds;
    if (fscanf(f, "%lf", &seconds) == 1)
        offset_ns = (long long)(seconds * 1e9);
    fclose(f);
}

static void shift(struct timespec *ts) {
    refresh();
    long long ns = (long long)ts->tv_sec * 1000000000LL + ts->tv_nsec + offset_ns;
    ts->tv_sec = (time_t)(ns / 1000000000LL);
    ts->tv_nsec = (long)(ns % 1000000000LL);
    if (ts->tv_nsec < 0) {
        ts->tv_nsec += 1000000000L;
        ts->tv_sec -= 1;
    }
}

int clock_gettime(clockid_t id, struct timespec *ts) {
    if (real_clock_gettime == NULL)
        real_clock_gettime = (int (*)(clockid_t, struct timespec *))dlsym(RTLD_NEXT, "clock_gettime");
    int rc = real_clock_gettime(id, ts);
    if (rc == 0 && (id == CLOCK_REALTIME || id == CLOCK_REALTIME_COARSE))
        shift(ts);
    return rc;
}

int gettimeofday(struct timeval *tv, void *tz) {
    struct timespec ts;
    int rc = clock_gettime(CLOCK_REALTIME, &ts);
    (void)tz;
    if (rc == 0 && tv != NULL) {
        tv->tv_sec = ts.tv_sec;
        tv->tv_usec = ts.tv_nsec / 1000;
    }
    return rc;
}

time_t time(time_t *t) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    if (t != NULL)
        *t = ts.tv_sec;
    return ts.tv_sec;
}
