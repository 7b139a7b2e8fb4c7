"""A CPU quota for this process: a Raspberry Pi 4 core's worth of this machine (issue 34).

One Pi 4 core does about a quarter of what one core of a recent x86 machine does, so the
companion is tried on the vehicle's budget by running it in a cgroup whose CPU bandwidth is
``percent`` of one core: cgroup v2 ``cpu.max`` where the v2 hierarchy has the ``cpu``
controller, else v1's ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``. Both need root (or a
delegated sub-tree).

The period is 10 ms, not the kernel's default 100 ms: with 100 ms a process at 25 % runs
at full speed for 25 ms and then stands still for 75 ms, which is a fast computer that
stops, not a slow one; a 30 frames/s pipeline would see every third frame wait 75 ms. At
10 ms the stalls are shorter than a frame interval, as on a slow core that never stops.
:func:`throttling` reads the process's own group's ``cpu.stat`` (this quota's or any other,
systemd's ``CPUQuota=``): the periods that ran out of quota, for the status line.
"""

from __future__ import annotations

import atexit
import logging
import os
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("companion.runtime.cpu_quota")

CGROUP_ROOT = Path("/sys/fs/cgroup")
PERIOD_US = 10_000
GROUP_PREFIX = "rov-companion"


class QuotaUnavailable(RuntimeError):
    """No writable CPU controller: why, in one line."""


@dataclass(frozen=True)
class CpuQuota:
    """The cgroup this process runs in: its directory, v1 or v2, the share of one core."""

    path: Path
    version: int
    percent: float
    period_us: int = PERIOD_US

    @property
    def quota_us(self) -> int:
        return quota_us(self.percent, self.period_us)


def quota_us(percent: float, period_us: int = PERIOD_US) -> int:
    """Run time per period for ``percent`` of one core (the kernel's floor is 1 ms)."""
    if not 0.0 < percent <= 100.0 * (os.cpu_count() or 1):
        raise QuotaUnavailable(f"a CPU quota of {percent:g} % is out of range")
    return max(1000, round(period_us * percent / 100.0))


@dataclass(frozen=True)
class Throttling:
    """A CPU cgroup's bandwidth counters (``cpu.stat``): periods elapsed with work to do,
    periods whose quota ran out, the time its threads stood throttled (summed over CPUs)."""

    periods: int
    throttled: int
    throttled_s: float


def own_cpu_stat(root: Path = CGROUP_ROOT, proc_cgroup: Path = Path("/proc/self/cgroup")
                 ) -> Path | None:
    """The ``cpu.stat`` of this process's CPU cgroup (v1 ``cpu`` or v2) when it keeps
    bandwidth counters (a quota is set on it); None elsewhere."""
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        _, controllers, group = line.split(":", 2)
        if controllers and "cpu" not in controllers.split(","):
            continue
        bases = [root / controllers] if controllers else [root, root / "unified"]
        for base in bases:
            stat = base / group.lstrip("/") / "cpu.stat"
            if throttling(stat) is not None:
                return stat
    return None


def throttling(stat: Path) -> Throttling | None:
    """The counters of one ``cpu.stat`` (v1 ``throttled_time`` ns, v2 ``throttled_usec``);
    None if unreadable or without bandwidth counters."""
    try:
        fields = dict(line.split() for line in stat.read_text().splitlines() if line)
        if "throttled_usec" in fields:
            throttled_s = int(fields["throttled_usec"]) * 1e-6
        else:
            throttled_s = int(fields["throttled_time"]) * 1e-9
        return Throttling(int(fields["nr_periods"]), int(fields["nr_throttled"]), throttled_s)
    except (OSError, KeyError, ValueError):
        return None


def _mounts(root: Path) -> list[tuple[int, Path]]:
    """CPU hierarchies under ``root``, best first: (version, mount directory)."""
    found: list[tuple[int, Path]] = []
    for base in (root, root / "unified"):
        controllers = base / "cgroup.controllers"
        if controllers.is_file() and "cpu" in controllers.read_text().split():
            found.append((2, base))
    for name in ("cpu", "cpu,cpuacct", "cpuacct,cpu"):
        if (root / name / "cpu.cfs_quota_us").is_file():
            found.append((1, root / name))
            break
    return found


def enter(percent: float, pid: int | None = None, root: Path = CGROUP_ROOT) -> CpuQuota:
    """Move process ``pid`` (default: this one, every thread) into a cgroup limited to
    ``percent`` of one core; the group is removed when this process exits.

    Raises :class:`QuotaUnavailable` with the reason when no hierarchy can be written.
    """
    pid = os.getpid() if pid is None else pid
    q = quota_us(percent)
    mounts = _mounts(root)
    if not mounts:
        raise QuotaUnavailable(f"no cgroup CPU controller under {root} (neither v2 "
                               "cpu.max nor v1 cpu.cfs_quota_us)")
    errors = []
    for version, base in mounts:
        group = base / f"{GROUP_PREFIX}-{pid}"
        try:
            if version == 2:
                (base / "cgroup.subtree_control").write_text("+cpu")
                group.mkdir(exist_ok=True)
                (group / "cpu.max").write_text(f"{q} {PERIOD_US}")
            else:
                group.mkdir(exist_ok=True)
                (group / "cpu.cfs_period_us").write_text(str(PERIOD_US))
                (group / "cpu.cfs_quota_us").write_text(str(q))
            (group / "cgroup.procs").write_text(str(pid))
        except OSError as e:
            errors.append(f"v{version} {base}: {e.strerror or e}")
            continue
        quota = CpuQuota(group, version, percent)
        atexit.register(leave, quota, pid)
        log.info("CPU quota: %g %% of one core (%d of %d us, cgroup v%d %s)", percent, q,
                 PERIOD_US, version, group)
        return quota
    raise QuotaUnavailable("cannot set a CPU quota (needs root): " + "; ".join(errors))


def leave(quota: CpuQuota, pid: int | None = None) -> None:
    """Move ``pid`` back to the hierarchy's root group and remove the quota's group."""
    pid = os.getpid() if pid is None else pid
    try:
        (quota.path.parent / "cgroup.procs").write_text(str(pid))
    except OSError:
        pass  # already gone (a child that exited)
    try:
        quota.path.rmdir()
    except OSError:
        pass  # still has members; the kernel keeps an empty group harmlessly

