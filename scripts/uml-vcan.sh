#!/usr/bin/env bash
# Run CMD inside a user-mode Linux kernel that has SocketCAN and vcan0.
#
#   scripts/uml-vcan.sh CMD [ARGS...]
#   e.g. scripts/uml-vcan.sh python -m pytest tests/test_uml_vcan.py -q -m socketcan
#
# For machines whose kernel lacks SocketCAN: Debian's user-mode-linux (kernel 6.1, CAN as
# modules) boots with the host filesystem as root (hostfs), loads can-dev, can, can-raw,
# can-bcm and vcan, creates vcan0, brings up lo, cds to the caller's directory and runs CMD
# with the caller's exported environment. No network is needed inside.
#
# CMD's stdout arrives on stdout and its stderr on stderr (a second UML console); the
# wrapper exits with CMD's exit code (UML's own exit code is not CMD's), 124 when the
# whole run exceeded UML_VCAN_TIMEOUT_S (default 1800 s; UML is then killed), 125 when
# UML died first.
#
# Environment: UML_VCAN_TIMEOUT_S, UML_VCAN_MEM (default 1G), UML_VCAN_VERBOSE=1 (print
# boot and run times to stderr).
#
# Needs: apt-get install -y user-mode-linux kmod can-utils; and a C compiler for the
# xstate shim below (hosts with AMX/AVX-512 need it, others run without it).
set -euo pipefail

me="uml-vcan.sh"
if [ "$#" -eq 0 ]; then
    echo "usage: $me CMD [ARGS...]" >&2
    exit 2
fi
uml="$(command -v linux.uml || true)"
if [ -z "$uml" ]; then
    echo "$me: linux.uml not found; install it: apt-get install -y user-mode-linux kmod can-utils" >&2
    exit 2
fi
if [ ! -d /usr/lib/uml/modules ]; then
    echo "$me: /usr/lib/uml/modules missing; reinstall user-mode-linux" >&2
    exit 2
fi
timeout_s="${UML_VCAN_TIMEOUT_S:-1800}"
mem="${UML_VCAN_MEM:-1G}"

work="$(mktemp -d "${TMPDIR:-/tmp}/uml-vcan.XXXXXX")"
chmod 700 "$work"
uml_pid=""
cleanup() {
    if [ -n "$uml_pid" ]; then
        kill -KILL -- "-$uml_pid" 2>/dev/null || kill -KILL "$uml_pid" 2>/dev/null || true
    fi
    rm -rf "$work"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# --- xstate shim -----------------------------------------------------------------------
# UML 6.1 saves and restores its processes' FPU state with PTRACE_{GET,SET}REGSET
# NT_X86_XSTATE using a fixed 832-byte buffer. A host kernel refuses SETREGSET unless the
# buffer is the host's full XSAVE size (11008 bytes with AMX), so UML's init dies at once
# ("ptrace set fp regs failed, errno = 14"). This LD_PRELOAD shim serves UML's short buffer
# from a full-size copy kept per buffer address, so the AVX-512/AMX state of every UML
# thread is preserved, not only the part UML knows about. Other ptrace calls pass through.
shim_source() {
cat <<'EOF'
#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/syscall.h>
#include <sys/types.h>
#include <sys/uio.h>
#include <unistd.h>

#define SLOTS 1024u
#define PROBE_BYTES 65536u

static struct slot { void *owner; unsigned char *blob; } slots[SLOTS];
static size_t host_bytes;
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static long regset(long req, pid_t pid, void *buf, size_t *len) {
    struct iovec iov = { buf, *len };
    long r = syscall(SYS_ptrace, req, (long)pid, (long)NT_X86_XSTATE, (long)&iov);
    *len = iov.iov_len;
    return r;
}

static int probe(pid_t pid) {
    if (host_bytes) return 0;
    unsigned char *tmp = malloc(PROBE_BYTES);
    size_t len = PROBE_BYTES;
    if (!tmp) return -1;
    long r = regset(PTRACE_GETREGSET, pid, tmp, &len);
    free(tmp);
    if (r < 0) return -1;
    host_bytes = len;
    return 0;
}

/* 1: handled, result in *out; 0: pass the call through unchanged. */
static int xstate(int req, pid_t pid, struct iovec *iov, long *out) {
    size_t want = iov->iov_len, len;
    if (probe(pid) < 0 || want >= host_bytes) return 0;
    struct slot *s = &slots[((uintptr_t)iov->iov_base >> 4) % SLOTS];
    if (!s->blob && !(s->blob = malloc(host_bytes))) return 0;
    len = host_bytes;
    if (req == PTRACE_GETREGSET) {
        *out = regset(PTRACE_GETREGSET, pid, s->blob, &len);
        if (*out == 0) { memcpy(iov->iov_base, s->blob, want); s->owner = iov->iov_base; }
        return 1;
    }
    if (s->owner != iov->iov_base) {
        /* no saved copy for this buffer: start from the target's current full state */
        *out = regset(PTRACE_GETREGSET, pid, s->blob, &len);
        if (*out < 0) return 1;
        s->owner = iov->iov_base;
        len = host_bytes;
    }
    memcpy(s->blob, iov->iov_base, want);
    *out = regset(PTRACE_SETREGSET, pid, s->blob, &len);
    return 1;
}

long ptrace(enum __ptrace_request req, ...) {
    static ptrace_fn real;
    va_list ap;
    va_start(ap, req);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);
    if ((req == PTRACE_GETREGSET || req == PTRACE_SETREGSET) && (uintptr_t)addr == NT_X86_XSTATE && data) {
        long out = 0;
        pthread_mutex_lock(&lock);
        int handled = xstate(req, pid, data, &out);
        pthread_mutex_unlock(&lock);
        if (handled) return out;
    }
    if (!real) real = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return real(req, pid, addr, data);
}
EOF
}

build_shim() {
    local cc sum dir so
    cc="$(command -v cc || command -v gcc || true)"
    [ -n "$cc" ] || return 1
    sum="$(shim_source | sha256sum | cut -c1-16)"
    dir="${XDG_CACHE_HOME:-${HOME:-/nonexistent}/.cache}/sbds-uml-vcan"
    mkdir -p "$dir" 2>/dev/null || dir="$work"
    so="$dir/xstate-shim-$sum.so"
    if [ ! -s "$so" ]; then
        shim_source >"$work/shim.c"
        "$cc" -shared -fPIC -O2 -o "$so.tmp.$$" "$work/shim.c" -ldl -lpthread 2>"$work/cc.log" || return 1
        mv -f "$so.tmp.$$" "$so"
    fi
    echo "$so"
}

preload=""
if shim="$(build_shim)"; then
    preload="$shim"
else
    echo "$me: warning: no C compiler for the xstate shim; UML may die on hosts with AVX-512/AMX" >&2
fi

# --- the init script UML runs as PID 1 -------------------------------------------------
export -p | grep -Ev '^declare -x (PWD|OLDPWD|SHLVL|_)=' >"$work/env.sh" || true
chmod 600 "$work/env.sh"
printf -v cmd_quoted '%q ' "$@"
printf -v cwd_quoted '%q' "$PWD"
printf -v work_quoted '%q' "$work"
begin="@@SBDS-UML-BEGIN-$$@@"
end="@@SBDS-UML-END-$$@@"
bash_path="$(command -v bash)"

cat >"$work/init" <<EOF
#!$bash_path
# Generated by $me: PID 1 of the UML guest.
work=$work_quoted
fail() { echo "$me (guest): \$*" >/dev/tty1; echo 125 >"\$work/rc"; sync; halt -f 2>/dev/null || echo o >/proc/sysrq-trigger; exit 1; }
mount -t proc proc /proc || fail "mount /proc"
mount -t sysfs sysfs /sys || fail "mount /sys"
mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev || fail "mount /dev"
mkdir -p /dev/shm /dev/pts
mount -t tmpfs -o mode=1777 tmpfs /dev/shm || fail "mount /dev/shm"
mount -t devpts devpts /dev/pts 2>/dev/null || true
stty -onlcr 2>/dev/null; stty -onlcr </dev/tty1 >/dev/tty1 2>/dev/null
mods=/usr/lib/uml/modules/\$(uname -r)/kernel
for m in drivers/net/can/dev/can-dev.ko net/can/can.ko net/can/can-raw.ko net/can/can-bcm.ko drivers/net/can/vcan.ko; do
    insmod "\$mods/\$m" || fail "insmod \$mods/\$m failed"
done
ip link set lo up || fail "ip link set lo up"
ip link add dev vcan0 type vcan || fail "ip link add vcan0"
ip link set up vcan0 || fail "ip link set up vcan0"
. "\$work/env.sh"
cd $cwd_quoted || fail "cd $cwd_quoted"
date +%s.%N >"\$work/booted"
echo "$begin"
$cmd_quoted 2>/dev/tty1
rc=\$?
echo "$end"
echo "\$rc" >"\$work/rc"
sync
halt -f 2>/dev/null || echo o >/proc/sysrq-trigger
EOF
chmod 700 "$work/init"

# --- boot ------------------------------------------------------------------------------
# linux.uml calls setsid(), so its pid is the process group of UML and all its helper
# processes: the group kill below reaches them all (a plain kill of the main process
# leaves its ptrace-stopped helpers holding the console open). UML runs in the background
# behind a FIFO so the wrapper waits for UML itself, not for EOF on its output.
mkfifo "$work/console" "$work/never"
start="$(date +%s.%N)"
set +e
{ tee "$work/console.log" | sed -u -n -e 's/\r$//' -e "/^$begin\$/,/^$end\$/{/^@@SBDS-UML-/!p}"; } \
    <"$work/console" &
reader_pid=$!
env ${preload:+LD_PRELOAD="$preload"} "$uml" "mem=$mem" rootfstype=hostfs rootflags=/ rw "init=$work/init" \
    quiet con=null con0=fd:0,fd:1 con1=null,fd:2 </dev/null >"$work/console" &
uml_pid=$!
kill_uml() { kill -KILL -- "-$uml_pid" 2>/dev/null || kill -KILL "$uml_pid" 2>/dev/null; }
# Watchdog with a builtin wait (read on a FIFO nobody writes), so no sleep outlives it.
( read -r -t "$timeout_s" -u 9 9<>"$work/never"; touch "$work/timed_out"; kill_uml ) &
watchdog_pid=$!
wait "$uml_pid"
uml_status=$?
kill "$watchdog_pid" 2>/dev/null
kill_uml
uml_pid=""
wait "$reader_pid" "$watchdog_pid" 2>/dev/null
set -e
finish="$(date +%s.%N)"

if [ "${UML_VCAN_VERBOSE:-0}" = "1" ] && [ -s "$work/booted" ]; then
    awk -v s="$start" -v b="$(cat "$work/booted")" -v f="$finish" \
        'BEGIN { printf "uml-vcan.sh: vcan0 ready %.2f s after start; total %.2f s\n", b - s, f - s }' >&2
fi
if [ -e "$work/timed_out" ]; then
    echo "$me: timed out after ${timeout_s} s (UML_VCAN_TIMEOUT_S)" >&2
    exit 124
fi
if [ ! -s "$work/rc" ]; then
    echo "$me: UML exited ($uml_status) before CMD finished; last console lines:" >&2
    tail -n 20 "$work/console.log" | sed 's/\r$//' >&2
    exit 125
fi
exit "$(cat "$work/rc")"
