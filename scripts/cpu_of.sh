#!/usr/bin/env bash
# The whole machine's busy CPU time over one command (from /proc/stat before and after):
#   scripts/cpu_of.sh sbds-bench run bench/campaigns/paper.toml --out runs/serial
# prints wall time, busy and idle CPU-seconds, and the mean number of busy cores. On a
# 2-core machine a serial run's busy cores bound what --workers 2 can gain: at most
# 2 / busy cores, even if running two HILs side by side cost nothing extra.
set -u
if [ "$#" -eq 0 ]; then echo "usage: cpu_of.sh CMD [ARGS...]" >&2; exit 2; fi
read -r _ u n s i w q sq _ < /proc/stat
t0=$(date +%s.%N); b0=$((u + n + s + q + sq)); i0=$((i + w))
"$@"
rc=$?
read -r _ u n s i w q sq _ < /proc/stat
t1=$(date +%s.%N); b1=$((u + n + s + q + sq)); i1=$((i + w))
hz=$(getconf CLK_TCK)
python3 -c "
wall = $t1 - $t0; busy = ($b1 - $b0) / $hz; idle = ($i1 - $i0) / $hz
print(f'cpu_of: exit {$rc}, wall {wall:.1f} s, busy {busy:.1f} CPU-s (user+nice+system+irq), '
      f'idle {idle:.1f} CPU-s, mean busy cores {busy / wall:.2f}')"
exit $rc
