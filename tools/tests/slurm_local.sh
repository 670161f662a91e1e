#!/bin/bash
# Opt-in test of the Slurm path of `sago-fit --batch` on a real single-node Slurm: configures
# slurmctld and slurmd for this host in a temporary folder, starts munged, slurmctld and slurmd,
# submits the job-array script that `sago-fit --batch ... --emit-slurm` writes (3 shards of a
# 5-scene split), waits for it, checks that every scene was fitted exactly once by its shard
# and that `sago-eval run` makes one table of them, then stops the daemons.
#
# Needs root and Debian's slurm-wlm and munge (installed with apt-get when missing). Not part
# of `cargo test`; run it after building the tools:
#
#   cargo build -p sago-tools && tools/tests/slurm_local.sh [TARGET_DIR/debug]
#
# Exit status 0 when the job array ran and its outputs check out.
set -euo pipefail

BIN="${1:-${CARGO_TARGET_DIR:-target}/debug}"
BIN="$(cd "$BIN" && pwd)"
for t in sago-fit sago-gen sago-eval; do
    [ -x "$BIN/$t" ] || { echo "slurm_local: $BIN/$t not found; build with cargo build -p sago-tools" >&2; exit 1; }
done
if [ "$(id -u)" != 0 ]; then
    echo "slurm_local: needs root (it starts munged, slurmctld and slurmd)" >&2
    exit 1
fi
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi

W="$(mktemp -d /tmp/sago-slurm.XXXXXX)"
HOST="$(hostname -s)"
CPUS="$(nproc)"
MEM_MB="$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 / 2 ))"
chmod 755 "$W"
mkdir -p "$W/state" "$W/spool" "$W/log" "$W/munge"
chown munge:munge "$W/munge"
chmod 700 "$W/munge"
SOCK="$W/munge/munge.socket"
export SLURM_CONF="$W/slurm.conf"
cat >"$SLURM_CONF" <<EOF
ClusterName=sagolocal
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
SlurmctldPort=16817
SlurmdPort=16818
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$SOCK
StateSaveLocation=$W/state
SlurmdSpoolDir=$W/spool
SlurmctldPidFile=$W/slurmctld.pid
SlurmdPidFile=$W/slurmd.pid
SlurmctldLogFile=$W/log/slurmctld.log
SlurmdLogFile=$W/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=local Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
# slurmd 22.05 initialises a cgroup plugin even with proctrack/linuxproc and task/none; it
# reads cgroup.conf next to slurm.conf. Use the hierarchy this machine mounts.
if [ -f /sys/fs/cgroup/cgroup.controllers ]; then CG=cgroup/v2; else CG=cgroup/v1; fi
printf 'CgroupPlugin=%s\nCgroupMountpoint=/sys/fs/cgroup\n' "$CG" >"$W/cgroup.conf"

MUNGE_PID=""
cleanup() {
    set +e
    scontrol shutdown >/dev/null 2>&1
    sleep 1
    for f in "$W/slurmd.pid" "$W/slurmctld.pid"; do
        if [ -f "$f" ]; then
            p="$(cat "$f")"
            kill "$p" 2>/dev/null
            for _ in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
        fi
    done
    [ -n "$MUNGE_PID" ] && kill "$MUNGE_PID" 2>/dev/null
    [ -f "$W/munge/munged.pid" ] && kill "$(cat "$W/munge/munged.pid")" 2>/dev/null
    if [ "${KEEP:-0}" = 1 ]; then echo "slurm_local: kept $W"; else rm -rf "$W"; fi
}
trap cleanup EXIT

# munged with its own socket, so a system munged (if any) is left alone.
runuser -u munge -- munged --socket="$SOCK" --pid-file="$W/munge/munged.pid" \
    --log-file="$W/munge/munged.log" --seed-file="$W/munge/munged.seed" --force
for _ in $(seq 50); do [ -S "$SOCK" ] && break; sleep 0.1; done
[ -S "$SOCK" ] || { echo "slurm_local: munged did not start" >&2; cat "$W/munge/munged.log" >&2; exit 1; }

slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
for _ in $(seq 60); do
    state="$(sinfo -h -N -o %T 2>/dev/null | head -1 || true)"
    [ "$state" = idle ] && break
    sleep 1
done
if [ "$state" != idle ]; then
    echo "slurm_local: the node did not become idle (state: '${state:-none}')" >&2
    tail -20 "$W/log/slurmctld.log" "$W/log/slurmd.log" >&2 || true
    exit 1
fi
echo "slurm_local: single-node Slurm up on $HOST ($CPUS CPUs)"

# A 5-scene split, 3 shards.
"$BIN/sago-gen" --out "$W/data" --train 5 --test 0 --views 6 --res 32 --points 600 >/dev/null
"$BIN/sago-fit" --batch "$W/data/train" --out "$W/run" --iterations 60 --identity span \
    --emit-slurm "$W/fit.sbatch" --shards 3 --sbatch=--time=0:20:00
cat "$W/fit.sbatch"
sbatch --wait "$W/fit.sbatch"
sacct >/dev/null 2>&1 || true
echo "slurm_local: job array finished; logs:"
for f in "$W/run/slurm/"*.log; do echo "== $f"; cat "$f"; done

fail=0
for t in 0 1 2; do
    m="$W/run/manifest.shard-$t-of-3.json"
    [ -f "$m" ] || { echo "slurm_local: missing $m" >&2; fail=1; continue; }
    got="$(grep -o '"scene": "[^"]*"' "$m" | cut -d'"' -f4 | tr '\n' ' ')"
    want=""
    for k in 0 1 2 3 4; do [ $((k % 3)) = "$t" ] && want+="train_0000$k "; done
    [ "$got" = "$want" ] || { echo "slurm_local: shard $t fitted '$got', expected '$want'" >&2; fail=1; }
    grep -q '"status": "failed"' "$m" && { echo "slurm_local: shard $t has failures" >&2; fail=1; }
done
n="$(ls "$W/run/scenes" | wc -l)"
[ "$n" = 5 ] || { echo "slurm_local: $n scene folders, expected 5" >&2; ls -a "$W/run/scenes" >&2; fail=1; }
"$BIN/sago-eval" run "$W/run" | tail -8
[ "$fail" = 0 ] && echo "slurm_local: ok: 5 scenes fitted by 3 Slurm array tasks, merged by sago-eval run"
exit "$fail"
