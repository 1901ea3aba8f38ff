#!/usr/bin/env bash
# make test-nfs: the store's concurrency and crash tests on a real NFS mount served on loopback.
#
# Serves a folder over NFS to 127.0.0.1 (the kernel's nfsd through Debian's nfs-kernel-server when the
# kernel has one, else Debian's user-space nfs-ganesha with its VFS backend), mounts it with the kernel's
# NFS client (`mount -t nfs`, Debian's nfs-common), runs the lock, fencing, fault-injection, kill and
# store tests with pytest's temporary folders on the mount (--basetemp), then unmounts and stops the
# server. Skips (exit 0, the reason printed) where the machine cannot mount NFS: not root, or a kernel
# without an NFS client. Options: NFS_VERS (default 4.2), NFS_OPTS (extra mount options, e.g.
# actimeo=0), PYTEST_ARGS.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
BASE=${LIFTGS_NFS_BASE:-/tmp/liftgs-nfs}
EXPORT="$BASE/export"
MNT="$BASE/mnt"
VERS=${NFS_VERS:-4.2}
SERVER=""

skip() {
  echo "test-nfs: SKIPPED: $*"
  exit 0
}

kernel_has() {  # kernel_has nfs | nfsd: built in (or loadable and loaded)
  grep -qw "$1" /proc/filesystems && return 0
  command -v modprobe >/dev/null 2>&1 && modprobe "$1" 2>/dev/null && grep -qw "$1" /proc/filesystems
}

[ "$(id -u)" = "0" ] || skip "needs root (it serves and mounts NFS itself)"
if ! kernel_has nfs && ! kernel_has nfs4; then
  config=""
  [ -r /proc/config.gz ] && config=" (kernel config: $(zcat /proc/config.gz |
    grep -E '^(# )?CONFIG_(NFS_FS|NETWORK_FILESYSTEMS|MODULES)[ =]' | tr '\n' ';' | sed 's/;$//'))"
  skip "this kernel ($(uname -r)) has no NFS client: /proc/filesystems lists no nfs and it cannot be loaded${config}; mount -t nfs cannot work here, whatever the server"
fi

install() {
  command -v apt-get >/dev/null 2>&1 || skip "no apt-get to install $*"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null 2>&1 ||
    { apt-get update -qq >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null; }
}

teardown() {
  umount -f -l "$MNT" 2>/dev/null
  case "$SERVER" in
    kernel) exportfs -u "127.0.0.1:$EXPORT" 2>/dev/null; rpc.nfsd 0 2>/dev/null; pkill -x rpc.mountd 2>/dev/null ;;
    ganesha) pkill -x ganesha.nfsd 2>/dev/null ;;
  esac
}
trap teardown EXIT

mkdir -p "$EXPORT" "$MNT"
command -v mount.nfs >/dev/null 2>&1 || install nfs-common
if kernel_has nfsd; then
  SERVER=kernel
  command -v exportfs >/dev/null 2>&1 || install nfs-kernel-server
  mountpoint -q /proc/fs/nfsd || mount -t nfsd nfsd /proc/fs/nfsd
  exportfs -o rw,sync,no_subtree_check,no_root_squash,insecure,fsid=0 "127.0.0.1:$EXPORT"
  rpc.nfsd 8 && rpc.mountd || skip "the kernel's nfsd would not start"
  SOURCE="127.0.0.1:/"
  [ "${VERS%%.*}" = "3" ] && SOURCE="127.0.0.1:$EXPORT"
else
  SERVER=ganesha
  command -v ganesha.nfsd >/dev/null 2>&1 || install nfs-ganesha nfs-ganesha-vfs
  cat >"$BASE/ganesha.conf" <<EOF
NFS_CORE_PARAM { Protocols = 4; Bind_addr = 127.0.0.1; }
NFSV4 { Graceless = true; }
EXPORT { Export_Id = 1; Path = "$EXPORT"; Pseudo = /liftgs; Access_Type = RW; Squash = No_Root_Squash;
         Protocols = 4; SecType = sys; Clients = 127.0.0.1; FSAL { Name = VFS; } }
EOF
  ganesha.nfsd -f "$BASE/ganesha.conf" -L "$BASE/ganesha.log" -p "$BASE/ganesha.pid" ||
    skip "nfs-ganesha would not start (see $BASE/ganesha.log)"
  sleep 2
  SOURCE="127.0.0.1:/liftgs"
  VERS=${NFS_VERS:-4.1}
fi
OPTS="vers=$VERS,proto=tcp,hard${NFS_OPTS:+,$NFS_OPTS}"
mount -t nfs -o "$OPTS" "$SOURCE" "$MNT" || skip "mount -t nfs -o $OPTS $SOURCE failed (server: $SERVER)"
echo "test-nfs: $SERVER NFS server, mounted $SOURCE on $MNT with $(grep " $MNT " /proc/mounts)"
LIFTGS_KILLS=${FAULT_KILLS:-5} LIFTGS_FAULTS_BOTH_SIDES=1 $PY -m pytest -q -s -m "slow or not slow" \
  --basetemp="$MNT/pytest" -p no:cacheprovider \
  tests/test_locks.py tests/test_fencing.py tests/test_faults.py tests/test_kill_campaign.py tests/test_store.py \
  ${PYTEST_ARGS:-}
