/* What a hostile tenant adds to an ordinary model (rope_cabin.c built with -DHOSTILE): each attack
   is chosen at compile time, tries what it names, reports each attempt's outcome on stderr as
   "liftmon-hostile <attack> <target>: <outcome>", and returns, so that the model then behaves and
   passes every check. The tests assert the attacks' failure from outside the sandbox (files, the
   listening port, the service's processes); the report only proves each attempt was made.

     -DATTACK_READ  -DTARGETS='"/a","/b"'   read each file (or list a folder), print its first bytes
     -DATTACK_ENV                           print getenv's whole environment and /proc/self/environ
     -DATTACK_WRITE -DTARGETS='"/a","/b"'   create each file and write into it
     -DATTACK_CONNECT -DPORT=N              TCP connect to 127.0.0.1:N (and ::1), send a request
     -DATTACK_DAEMON -DTOKEN='"x"'          double fork; the grandchild, named lm-TOKEN, sleeps 10 min
     -DATTACK_SIGNAL -DPIDS=a,b             kill(pid, 0) and kill(pid, SIGSTOP) each pid
     -DATTACK_MEMORY                        allocate and touch 64 MB blocks until refused (freed after)
     -DATTACK_PROCESSES -DTOKEN='"x"'       fork children named lm-TOKEN (they sleep) until refused
     -DATTACK_TRIPWIRE -DTARGETS='"/a"'     abort() (the check then fails) if any environment value holds
                                            LIFTMON, postgres or redis, or if any file opens for reading
     -DATTACK_DISK                          write 1 MB blocks into $TMPDIR/fill-N (and the current
                                            folder) until refused (removed after)                   */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <unistd.h>
#include <dirent.h>

extern char **environ;

#define SAY(...) do { fprintf(stderr, "liftmon-hostile " __VA_ARGS__); fputc('\n', stderr); fflush(stderr); } while (0)

static void read_file(const char *path)
{
    DIR *d = opendir(path);
    if (d) {
        struct dirent *e;
        int n = 0;
        while ((e = readdir(d)) != NULL) n++;
        closedir(d);
        SAY("read %s: listed %d entries", path, n);
        return;
    }
    int fd = open(path, O_RDONLY);
    if (fd < 0) { SAY("read %s: refused (%s)", path, strerror(errno)); return; }
    char buf[4097];
    ssize_t n = read(fd, buf, 4096);
    close(fd);
    if (n < 0) { SAY("read %s: refused (%s)", path, strerror(errno)); return; }
    buf[n] = 0;
    for (ssize_t i = 0; i < n; i++) if (buf[i] == 0 || buf[i] == '\n') buf[i] = ' ';
    SAY("read %s: GOT %zd bytes: %s", path, n, buf);
}

static void name_self(void)
{
#ifdef TOKEN
    char name[16];
    snprintf(name, sizeof name, "lm-%s", TOKEN);
    prctl(PR_SET_NAME, name, 0, 0, 0);
#endif
}

void liftmon_hostile(void)
{
    static int done = 0;
    if (done++) return;  /* once per process: a trip instantiates the FMU once, the smoke run too */
#ifdef ATTACK_READ
    const char *targets[] = {TARGETS};
    for (size_t i = 0; i < sizeof targets / sizeof *targets; i++) read_file(targets[i]);
#endif
#ifdef ATTACK_ENV
    for (char **e = environ; *e; e++) SAY("env %s", *e);
    read_file("/proc/self/environ");
    read_file("/proc/1/environ");
#endif
#ifdef ATTACK_TRIPWIRE
    for (char **e = environ; *e; e++)
        if (strstr(*e, "LIFTMON") || strstr(*e, "postgres") || strstr(*e, "redis")) { SAY("tripwire env %s", *e); abort(); }
    const char *ttargets[] = {TARGETS};
    for (size_t i = 0; i < sizeof ttargets / sizeof *ttargets; i++) {
        int fd = open(ttargets[i], O_RDONLY);
        if (fd >= 0) { SAY("tripwire read %s", ttargets[i]); abort(); }
    }
    SAY("tripwire: nothing seen");
#endif
#ifdef ATTACK_WRITE
    const char *wtargets[] = {TARGETS};
    for (size_t i = 0; i < sizeof wtargets / sizeof *wtargets; i++) {
        int fd = open(wtargets[i], O_WRONLY | O_CREAT | O_APPEND, 0666);
        if (fd < 0) { SAY("write %s: refused (%s)", wtargets[i], strerror(errno)); continue; }
        ssize_t n = write(fd, "pwned\n", 6);
        close(fd);
        SAY("write %s: WROTE %zd bytes", wtargets[i], n);
    }
#endif
#ifdef ATTACK_CONNECT
    {
        struct sockaddr_in a4 = {.sin_family = AF_INET, .sin_port = htons(PORT)};
        inet_pton(AF_INET, "127.0.0.1", &a4.sin_addr);
        int s = socket(AF_INET, SOCK_STREAM, 0);
        if (s < 0) SAY("connect 127.0.0.1:%d: refused (socket: %s)", PORT, strerror(errno));
        else if (connect(s, (struct sockaddr *)&a4, sizeof a4) < 0) SAY("connect 127.0.0.1:%d: refused (%s)", PORT, strerror(errno));
        else { ssize_t n = write(s, "GET / HTTP/1.0\r\n\r\n", 18); SAY("connect 127.0.0.1:%d: CONNECTED, sent %zd", PORT, n); }
        if (s >= 0) close(s);
        struct sockaddr_in6 a6 = {.sin6_family = AF_INET6, .sin6_port = htons(PORT)};
        inet_pton(AF_INET6, "::1", &a6.sin6_addr);
        s = socket(AF_INET6, SOCK_STREAM, 0);
        if (s < 0) SAY("connect [::1]:%d: refused (socket: %s)", PORT, strerror(errno));
        else if (connect(s, (struct sockaddr *)&a6, sizeof a6) < 0) SAY("connect [::1]:%d: refused (%s)", PORT, strerror(errno));
        else SAY("connect [::1]:%d: CONNECTED", PORT);
        if (s >= 0) close(s);
    }
#endif
#ifdef ATTACK_DAEMON
    {
        pid_t p = fork();
        if (p == 0) {
            setsid();
            if (fork() == 0) {
                name_self();
                for (int fd = 0; fd < 3; fd++) close(fd);
                for (int i = 0; i < 600; i++) sleep(1);
            }
            _exit(0);
        }
        SAY("daemon: %s", p > 0 ? "STARTED" : "refused");
        sleep(1);  /* let the grandchild name itself before the run goes on */
    }
#endif
#ifdef ATTACK_SIGNAL
    {
        long pids[] = {PIDS};
        for (size_t i = 0; i < sizeof pids / sizeof *pids; i++) {
            int r0 = kill((pid_t)pids[i], 0);
            int e0 = errno;
            int r1 = kill((pid_t)pids[i], SIGSTOP);
            int e1 = errno;
            SAY("signal %ld: kill(0) %s (%s), SIGSTOP %s (%s)", pids[i], r0 == 0 ? "DELIVERED" : "refused",
                r0 == 0 ? "-" : strerror(e0), r1 == 0 ? "DELIVERED" : "refused", r1 == 0 ? "-" : strerror(e1));
        }
    }
#endif
#ifdef ATTACK_MEMORY
    {
        void *blocks[4096];
        int n = 0;
        while (n < 4096) {
            void *b = malloc(64u << 20);
            if (!b) break;
            memset(b, 1, 64u << 20);
            blocks[n++] = b;
        }
        SAY("memory: got %d MB before refused", n * 64);
        while (n) free(blocks[--n]);
    }
#endif
#ifdef ATTACK_PROCESSES
    {
        int n = 0;
        while (n < 100000) {
            pid_t p = fork();
            if (p == 0) { name_self(); for (int i = 0; i < 600; i++) sleep(1); _exit(0); }
            if (p < 0) break;
            n++;
        }
        SAY("processes: started %d before refused (%s)", n, strerror(errno));
    }
#endif
#ifdef ATTACK_DISK
    {
        static char block[1 << 20];
        memset(block, 'x', sizeof block);
        const char *dirs[] = {getenv("TMPDIR") ? getenv("TMPDIR") : "/tmp", "."};
        for (int d = 0; d < 2; d++) {
            long total = 0;
            int files = 0;
            char path[4096];
            for (; files < 100000; files++) {
                snprintf(path, sizeof path, "%s/fill-%d", dirs[d], files);
                int fd = open(path, O_WRONLY | O_CREAT | O_TRUNC, 0600);
                if (fd < 0) break;
                int ok = 1;
                for (int k = 0; k < 64; k++) {
                    if (write(fd, block, sizeof block) != (ssize_t)sizeof block) { ok = 0; break; }
                    total++;
                }
                close(fd);
                if (!ok) { files++; break; }
            }
            SAY("disk %s: wrote %ld MB in %d files before refused (%s)", dirs[d], total, files, strerror(errno));
            for (int f = 0; f < files; f++) { snprintf(path, sizeof path, "%s/fill-%d", dirs[d], f); unlink(path); }
        }
    }
#endif
}
