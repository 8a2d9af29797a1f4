#!/usr/bin/env bash
# End-to-end test against a real single-node Slurm on this machine (Debian's slurm-wlm and
# munge): installs them if missing, starts munged, slurmctld and slurmd on localhost with a
# throw-away configuration, submits a 4-shard array job plus the dependent assemble job with
# submit.sh --wait, compares the assembled COG cell for cell with a single-process render of
# the same DEM, and stops the daemons it started. Needs root. Exit 0 = identical.
#
#   scripts/slurm/test-local-slurm.sh [DEM]     (default: data/bigtujunga_30m.tif)
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
dem=${1:-$root/data/bigtujunga_30m.tif}
bin=$root/target/release/terrain-ao
[ "$(id -u)" -eq 0 ] || { echo "slurm test: needs root to run the daemons" >&2; exit 1; }
[ -x "$bin" ] || (cd "$root" && cargo build --release --quiet)

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
  echo "slurm test: installing slurmctld slurmd slurm-client munge" >&2
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null
fi

work=$(mktemp -d /tmp/terrain-ao-slurm.XXXXXX)
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  for f in "$work/slurmd.pid" "$work/slurmctld.pid"; do
    [ -f "$f" ] && kill "$(cat "$f")" 2>/dev/null || true
  done
  [ -n "${munge_pid:-}" ] && kill "$munge_pid" 2>/dev/null || true
  sleep 1
  rm -rf "$work"
}
trap cleanup EXIT

# munge: its own key if there is none, its daemon under the munge user.
mkdir -p /run/munge /etc/munge /var/lib/munge /var/log/munge
if [ ! -s /etc/munge/munge.key ]; then
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
fi
chown -R munge:munge /run/munge /etc/munge /var/lib/munge /var/log/munge
chmod 0700 /etc/munge /var/lib/munge /var/log/munge
chmod 0400 /etc/munge/munge.key
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
  runuser -u munge -- /usr/sbin/munged --force
  munge_pid=$(pgrep -n munged || true)
  sleep 1
fi
munge -n | unmunge | grep -q 'STATUS: *Success' || { echo "slurm test: munge does not work" >&2; exit 1; }

mkdir -p "$work/spool" "$work/state"
conf=$work/slurm.conf
cat > "$conf" <<CONF
ClusterName=terrain-ao-test
SlurmctldHost=localhost
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
SlurmUser=root
SlurmdUser=root
SlurmdSpoolDir=$work/spool
StateSaveLocation=$work/state
SlurmctldLogFile=$work/slurmctld.log
SlurmdLogFile=$work/slurmd.log
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
ReturnToService=2
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$(nproc) RealMemory=2000 State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF=$conf
/usr/sbin/slurmctld -f "$conf"
/usr/sbin/slurmd -f "$conf" -N localhost
for _ in $(seq 1 30); do
  sinfo -h -o '%T' 2>/dev/null | grep -Eq 'idle|mixed|alloc' && break
  sleep 1
done
sinfo -h -o '%T' | grep -Eq 'idle|mixed|alloc' || { echo "slurm test: node never became idle" >&2; tail -20 "$work"/slurm*.log >&2; exit 1; }

args="--radius 10 --block 200 --output-type f32"
# shellcheck disable=SC2086
"$bin" ao "$dem" "$work/single.tif" $args --quiet
export TERRAIN_AO=$bin DEM=$dem OUTDIR=$work/parts OUT=$work/assembled.tif SHARDS=4 AO_ARGS=$args
"$root/scripts/slurm/submit.sh" --wait
ls "$work/parts"
python=/usr/bin/python3
"$python" - "$work/single.tif" "$work/assembled.tif" <<'PY'
import sys
from osgeo import gdal
import numpy as np
a = gdal.Open(sys.argv[1]).ReadAsArray()
b = gdal.Open(sys.argv[2]).ReadAsArray()
if a.shape != b.shape or not np.array_equal(a, b, equal_nan=True):
    sys.exit("slurm test: assembled output differs from the single-process render")
print(f"slurm test: 4 shards assembled == single process ({a.shape[1]} x {a.shape[0]} cells)")
PY
