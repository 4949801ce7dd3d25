#!/usr/bin/env bash
# Installs the OMAV flight stack on the vehicle's onboard computer (as root):
# the binary, the manifests, parameters, tasks, worlds and scenarios under /etc/omav, a service user `omav`,
# the systemd unit, and the CPU governor setting. docs/deploy.md walks through it.
#
#   deploy/install.sh [--prefix DIR] [--no-systemd] [--dry-run]
#
# --prefix DIR   install under DIR instead of / (for a staging tree or a test)
# --no-systemd   do not reload or enable the unit (no systemd in a container)
# --dry-run      print what would be done
set -euo pipefail
cd "$(dirname "$0")/.."

prefix=""
systemd=1
dry=0
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix="${2:?--prefix needs a directory}"; shift 2 ;;
    --no-systemd) systemd=0; shift ;;
    --dry-run) dry=1; shift ;;
    *) echo "install.sh: unknown option $1 (--prefix DIR, --no-systemd, --dry-run)" >&2; exit 2 ;;
  esac
done
run() { if [ "$dry" = 1 ]; then echo "+ $*"; else "$@"; fi; }

bin="${OMAV_BIN:-target/release/omav}"   # OMAV_BIN: another build (the tests use their own)
if [ ! -x "$bin" ]; then
  echo "install.sh: $bin not found: build it first with cargo build --release --workspace" >&2
  exit 2
fi

run install -d "$prefix/usr/local/bin" "$prefix/etc/omav" "$prefix/etc/systemd/system" "$prefix/usr/local/share/doc/omav"
run install -m 0755 "$bin" "$prefix/usr/local/bin/omav"
run cp -r deploy/params deploy/tasks deploy/worlds deploy/scenarios "$prefix/etc/omav/"
run install -m 0644 deploy/nuc.toml deploy/sim.toml "$prefix/etc/omav/"
run install -d "$prefix/etc/omav/link"
run install -m 0644 deploy/link/vehicle.toml "$prefix/etc/omav/link/"
run install -m 0644 deploy/systemd/omav-supervisor.service "$prefix/etc/systemd/system/"
run install -m 0644 docs/deploy.md docs/safety.md docs/runtime.md "$prefix/usr/local/share/doc/omav/"

if [ -z "$prefix" ] && ! id omav >/dev/null 2>&1; then
  run useradd --system --no-create-home --shell /usr/sbin/nologin omav
fi
# The MAVLink signing key (a manifest's run.mavlink_key): made here once, never replaced (the
# flight controller is given the same key); readable by the service user alone.
key="$prefix/etc/omav/mavlink.key"
if [ ! -e "$key" ]; then
  run "$prefix/usr/local/bin/omav" mavlink-key "$key"
  [ -z "$prefix" ] && run chown omav:omav "$key"
fi

# The ground link's user dictionary (deploy/link/vehicle.toml's `users`): made here once with
# the user `operator`, whose credentials file (operator.cred, mode 0600) goes to the ground
# station; never replaced. Readable by the service user alone.
users="$prefix/etc/omav/link/users"
if [ ! -e "$users" ]; then
  run "$prefix/usr/local/bin/omav" link-user "$users" operator --credentials "$prefix/etc/omav/link/operator.cred"
  [ -z "$prefix" ] && run chown omav:omav "$users" "$prefix/etc/omav/link/operator.cred"
fi

if [ -z "$prefix" ]; then
  # The flight chain's timing wants the cores at full speed (docs/deploy.md: isolcpus).
  for g in /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor; do
    [ -w "$g" ] && run sh -c "echo performance > $g"
  done
  if [ "$systemd" = 1 ]; then
    run systemctl daemon-reload
    run systemctl enable omav-supervisor.service
    echo "installed; start with: systemctl start omav-supervisor"
  fi
else
  echo "installed under $prefix"
fi
