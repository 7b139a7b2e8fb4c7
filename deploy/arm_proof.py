"""The install on ARM, proved under emulation (issue 30): Debian bookworm for armhf or arm64.

    sudo .venv/bin/python deploy/arm_proof.py --arch armhf [--arch arm64] [--work DIR]

For each architecture: a bookworm root filesystem made with ``debootstrap`` (kept in
``--work`` and reused), run through ``qemu-user-static`` by binfmt_misc; inside it the
install exactly as README.md says (``deploy/install.sh --systemd``), ``companion
check-config``, ``companion replay`` of a short synthetic clip whose CSV is compared with
this machine's own replay of the same clip (``TOLERANCE``), and ``companion run --source
synthetic`` sending to a pymavlink peer here that shows itself a simulator (SIM_STATE), so
that it gets HEARTBEAT and the navigation messages. It prints one line per step and a
summary, and writes ``WORK/ARCH/result.json``. Needs root, debootstrap, qemu-user-static,
binfmt-support; run with the project's own venv (its replay is the amd64 reference).

The chroot shares this machine's network, so the peer is on loopback. This machine reaches
the package registries through a proxy with its own certificate authority: its trust store
is copied into the root filesystem (a vehicle needs no such step).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from mav_peer import Peer, free_udp_port, wait_for  # noqa: E402

SUITE = "bookworm"
QEMU_HANDLER = {"armhf": "qemu-arm", "arm64": "qemu-aarch64"}
SRC_IN_ROOT = "/opt/src/rov-vision-companion"
# Per-frame agreement of the emulated replay with this machine's (OpenCV 4.6 and numpy
# 1.24 from Debian there, PyPI's wheels here; NEON against SSE): the largest difference
# over the clip, in the CSV's units, and the share of frames whose ok flags agree.
TOLERANCE = {"u_mps": 0.002, "v_mps": 0.002, "altitude_m": 0.002, "line_offset_m": 0.002,
             "line_angle_rad": 0.002}
FLAGS = ("supervisor_ok", "line_ok", "speed_ok", "altitude_ok")
MIN_FLAG_AGREEMENT = 0.98


@dataclass
class Step:
    name: str
    seconds: float
    ok: bool
    detail: str = ""


@dataclass
class Result:
    arch: str
    steps: list[Step] = field(default_factory=list)
    figures: dict[str, object] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.steps)


class ProofFailed(RuntimeError):
    pass


def log(msg: str) -> None:
    print(f"arm_proof: {msg}", flush=True)


def apt_mirror() -> str:
    """The Debian mirror this machine's apt uses (deb822 ``URIs:`` or a sources.list line)."""
    for path in sorted(Path("/etc/apt/sources.list.d").glob("*.sources")):
        for line in path.read_text().splitlines():
            if line.startswith("URIs:") and "security" not in line:
                return line.split()[1]
    for path in [Path("/etc/apt/sources.list"), *Path("/etc/apt/sources.list.d").glob("*.list")]:
        if path.exists():
            for line in path.read_text().splitlines():
                parts = line.split()
                if parts[:1] == ["deb"] and "security" not in line:
                    return next(p for p in parts[1:] if "://" in p)
    raise ProofFailed("no Debian mirror found in /etc/apt")


def enable_binfmt(arch: str) -> None:
    """binfmt_misc mounted and the architecture's qemu handler enabled (as root)."""
    root = Path("/proc/sys/fs/binfmt_misc")
    if not (root / "status").exists():
        subprocess.run(["mount", "-t", "binfmt_misc", "binfmt_misc", str(root)], check=True)
    handler = QEMU_HANDLER[arch]
    subprocess.run(["update-binfmts", "--enable", handler], check=False,
                   capture_output=True)
    if "enabled" not in (root / handler).read_text():
        raise ProofFailed(f"binfmt handler {handler} not enabled (qemu-user-static installed?)")


def du_mb(path: Path) -> float:
    out = subprocess.run(["du", "-smx", str(path)], capture_output=True, text=True, check=True)
    return float(out.stdout.split()[0])


class Chroot:
    """The root filesystem with /proc, /sys, /dev bound in while the proof runs."""

    MOUNTS = (("proc", "proc", ["-t", "proc", "proc"]), ("sys", "sys", ["-t", "sysfs", "sys"]),
              ("dev", "dev", ["--bind", "/dev"]), ("dev/pts", "dev/pts", ["--bind", "/dev/pts"]))

    def __init__(self, root: Path) -> None:
        self.root = root
        self.mounted: list[Path] = []

    def __enter__(self) -> Chroot:
        for _, rel, args in self.MOUNTS:
            target = self.root / rel
            target.mkdir(parents=True, exist_ok=True)
            subprocess.run(["mount", *args, str(target)], check=True)
            self.mounted.append(target)
        return self

    def __exit__(self, *exc) -> None:
        for target in reversed(self.mounted):
            subprocess.run(["umount", "-l", str(target)], check=False)

    def cmd(self, script: str) -> list[str]:
        return ["chroot", str(self.root), "/usr/bin/env", "-i", "HOME=/root",
                "PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
                "LANG=C.UTF-8", "/bin/sh", "-c", script]

    def run(self, script: str, timeout: float) -> subprocess.CompletedProcess:
        return subprocess.run(self.cmd(script), capture_output=True, text=True,
                              timeout=timeout)


def timed(result: Result, name: str, fn, *args) -> object:
    t0 = time.monotonic()
    try:
        value, detail = fn(*args)
    except (ProofFailed, subprocess.SubprocessError, OSError) as e:
        result.steps.append(Step(name, time.monotonic() - t0, False, str(e)[-2000:]))
        log(f"{result.arch} {name}: FAILED after {time.monotonic() - t0:.0f} s: {e}")
        raise ProofFailed(name) from e
    step = Step(name, round(time.monotonic() - t0, 1), True, detail)
    result.steps.append(step)
    log(f"{result.arch} {name}: ok in {step.seconds:.0f} s {detail}")
    return value


def checked(proc: subprocess.CompletedProcess, what: str) -> str:
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout)[-1500:]
        raise ProofFailed(f"{what} exited {proc.returncode}: {tail}")
    return proc.stdout


def make_rootfs(root: Path, arch: str) -> tuple[None, str]:
    marker = root / ".debootstrap-complete"
    if marker.exists():
        return None, f"(reused {root})"
    shutil.rmtree(root, ignore_errors=True)
    checked(subprocess.run(["debootstrap", f"--arch={arch}", "--variant=minbase",
                            "--include=ca-certificates", SUITE, str(root), apt_mirror()],
                           capture_output=True, text=True, timeout=3600), "debootstrap")
    marker.touch()
    return None, f"({du_mb(root):.0f} MB)"


def prepare(root: Path) -> tuple[None, str]:
    """The network's name service and trust store, systemd (as Raspberry Pi OS has it), the
    source tree as a user would have it after ``git clone``."""
    shutil.copy("/etc/resolv.conf", root / "etc/resolv.conf")
    shutil.copy("/etc/ssl/certs/ca-certificates.crt", root / "etc/ssl/certs/ca-certificates.crt")
    dest = root / SRC_IN_ROOT.lstrip("/")
    shutil.rmtree(dest, ignore_errors=True)
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    for rel in files:
        src = REPO / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return None, f"({len(files)} files of the checkout)"


def install(ch: Chroot) -> tuple[dict, str]:
    before = du_mb(ch.root)
    checked(ch.run("apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q "
                   "--no-install-recommends systemd", timeout=3600), "apt-get install systemd")
    mid = du_mb(ch.root)
    t0 = time.monotonic()
    out = checked(ch.run(f"cd {SRC_IN_ROOT} && deploy/install.sh --systemd", timeout=7200),
                  "deploy/install.sh --systemd")
    seconds = time.monotonic() - t0
    versions = next((ln for ln in out.splitlines() if "OpenCV" in ln), "")
    figures = {"install_seconds": round(seconds), "install_mb": round(du_mb(ch.root) - mid),
               "systemd_mb": round(mid - before),
               "venv_mb": round(du_mb(ch.root / "opt/companion/venv")),
               "versions": versions.removeprefix("install.sh: ")}
    enabled = ch.root / "etc/systemd/system/multi-user.target.wants/companion.service"
    if not enabled.is_symlink():
        raise ProofFailed("the unit is not enabled after install.sh --systemd")
    return figures, f"({figures['versions']}; {figures['install_mb']} MB in {seconds:.0f} s)"


def check_config(ch: Chroot) -> tuple[None, str]:
    out = checked(ch.run(f"/opt/companion/venv/bin/companion check-config "
                         f"{SRC_IN_ROOT}/config/companion.toml", timeout=600), "check-config")
    return None, f"({len(out.splitlines())} lines printed)"


def reference_clip(work: Path, frames: int) -> Path:
    """The clip and this machine's replay of it (once for every architecture)."""
    clip = work / f"clip-{frames}"
    if not (clip / "amd64.csv").exists():
        shutil.rmtree(clip, ignore_errors=True)
        companion = [sys.executable, "-m", "companion"]
        subprocess.run([*companion, "simulate", "--scenario", "clear", "--frames", str(frames),
                        "--out", str(clip)], check=True, capture_output=True, cwd=REPO)
        subprocess.run([*companion, "replay", str(clip / "video.avi"), "--config",
                        str(clip / "config.toml"), "--csv", str(clip / "amd64.csv")],
                       check=True, capture_output=True, cwd=REPO)
    return clip


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def compare(reference: list[dict], other: list[dict], truth: list[dict]) -> dict:
    """The largest per-frame difference of each estimate, the flags' agreement and both
    runs' velocity RMSE against the truth."""
    if len(reference) != len(other):
        raise ProofFailed(f"{len(other)} rows against {len(reference)}")
    out: dict[str, object] = {}
    for key, tol in TOLERANCE.items():
        diffs = [abs(float(a[key]) - float(b[key])) for a, b in zip(reference, other, strict=True)
                 if a[key] and b[key]]
        both = sum(1 for a, b in zip(reference, other, strict=True) if a[key] and b[key])
        out[f"max_diff_{key}"] = max(diffs, default=0.0)
        if out[f"max_diff_{key}"] > tol or both < 0.9 * sum(1 for a in reference if a[key]):
            raise ProofFailed(f"{key}: largest difference {out[f'max_diff_{key}']:.6f} "
                              f"(tolerance {tol}), {both} frames with both")
    agree = [sum(a[k] == b[k] for a, b in zip(reference, other, strict=True)) / len(reference)
             for k in FLAGS]
    out["flag_agreement"] = round(min(agree), 4)
    if out["flag_agreement"] < MIN_FLAG_AGREEMENT:
        raise ProofFailed(f"ok flags agree in only {out['flag_agreement']:.1%} of the frames")
    for name, rows in (("amd64", reference), ("arm", other)):
        err = [(float(r["u_mps"]) - float(t["u"])) ** 2
               + (float(r["v_mps"]) - float(t["v"])) ** 2
               for r, t in zip(rows, truth, strict=True) if r["u_mps"]]
        out[f"velocity_rmse_mmps_{name}"] = round(1000 * math.sqrt(sum(err) / len(err)), 3)
    return out


def replay(ch: Chroot, clip: Path) -> tuple[dict, str]:
    inside = ch.root / "tmp/clip"
    shutil.rmtree(inside, ignore_errors=True)
    shutil.copytree(clip, inside, ignore=shutil.ignore_patterns("*.csv"))
    shutil.copy(clip / "truth.csv", inside / "truth.csv")
    t0 = time.monotonic()
    checked(ch.run("/opt/companion/venv/bin/companion replay /tmp/clip/video.avi --config "
                   "/tmp/clip/config.toml --csv /tmp/clip/arm.csv", timeout=3600), "replay")
    seconds = time.monotonic() - t0
    truth = read_csv(clip / "truth.csv")
    figures = compare(read_csv(clip / "amd64.csv"), read_csv(inside / "arm.csv"), truth)
    figures["replay_seconds"] = round(seconds, 1)
    figures["frames"] = len(truth)
    return figures, (f"({len(truth)} frames in {seconds:.0f} s; velocity RMSE "
                     f"{figures['velocity_rmse_mmps_arm']} mm/s here, "
                     f"{figures['velocity_rmse_mmps_amd64']} on amd64; largest u difference "
                     f"{1000 * figures['max_diff_u_mps']:.3f} mm/s)")


def run_synthetic(ch: Chroot, work: Path, timeout: float) -> tuple[dict, str]:
    """``companion run --source synthetic`` to a peer with SIM_STATE, until it has got a
    HEARTBEAT and a VISION_POSITION_ESTIMATE; then SIGTERM and the tlog read back."""
    port = free_udp_port()
    peer = Peer(work, "--udpin", f"127.0.0.1:{port}", "--sim-state-hz", "10",
                "--attitude-hz", "20", "--duration", str(timeout + 60), name="peer")
    tlog = ch.root / "tmp/run.tlog"
    tlog.unlink(missing_ok=True)
    (ch.root / "tmp/run.toml").write_text('[web]\nlisten = ""\n')
    err = open(work / "run.stderr", "w")  # noqa: SIM115
    t0 = time.monotonic()
    proc = subprocess.Popen(ch.cmd(
        f"exec /opt/companion/venv/bin/companion run --config /tmp/run.toml --source synthetic "
        f"--mavlink udpout:127.0.0.1:{port} --tlog /tmp/run.tlog"), stderr=err,
        stdout=subprocess.DEVNULL)
    try:
        heartbeat = wait_for(lambda: peer.messages("HEARTBEAT"), timeout, step=0.5)
        t_hb = time.monotonic() - t0
        nav = wait_for(lambda: peer.messages("VISION_POSITION_ESTIMATE"), timeout, step=0.5)
        t_nav = time.monotonic() - t0
        time.sleep(5.0)
    finally:
        proc.terminate()
        try:
            code = proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait(10)
        err.close()
        peer.stop()
    if not heartbeat:
        raise ProofFailed(f"no HEARTBEAT in {timeout:.0f} s; stderr: "
                          f"{(work / 'run.stderr').read_text()[-1500:]}")
    if not nav:
        raise ProofFailed(f"HEARTBEAT but no VISION_POSITION_ESTIMATE in {timeout:.0f} s")
    from pymavlink import mavutil
    log_ = mavutil.mavlink_connection(str(tlog))
    kinds: dict[str, int] = {}
    while (m := log_.recv_match()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    hb = heartbeat[0]
    figures = {"first_heartbeat_s": round(t_hb, 1), "first_position_s": round(t_nav, 1),
               "heartbeat_type": hb.get("type"), "positions": len(peer.messages(
                   "VISION_POSITION_ESTIMATE")), "exit_code": code,
               "tlog_heartbeats": kinds.get("HEARTBEAT", 0),
               "tlog_positions": kinds.get("VISION_POSITION_ESTIMATE", 0)}
    if code != 0 or figures["tlog_positions"] == 0:
        raise ProofFailed(f"exit {code}, tlog {kinds}")
    return figures, (f"(HEARTBEAT after {t_hb:.0f} s, VISION_POSITION_ESTIMATE after "
                     f"{t_nav:.0f} s, exit {code} on SIGTERM, tlog {sum(kinds.values())} msgs)")


def prove(arch: str, work: Path, frames: int, run_timeout: float) -> Result:
    result = Result(arch)
    root = work / f"rootfs-{arch}"
    (work / arch).mkdir(parents=True, exist_ok=True)
    try:
        timed(result, "binfmt", lambda: (enable_binfmt(arch), QEMU_HANDLER[arch]))
        timed(result, "debootstrap", make_rootfs, root, arch)
        timed(result, "prepare", prepare, root)
        with Chroot(root) as ch:
            result.figures["install"] = timed(result, "install", install, ch)
            timed(result, "check-config", check_config, ch)
            clip = reference_clip(work, frames)
            result.figures["replay"] = timed(result, "replay", replay, ch, clip)
            result.figures["run"] = timed(result, "run", run_synthetic, ch, work / arch,
                                          run_timeout)
    except ProofFailed:
        pass
    (work / arch / "result.json").write_text(json.dumps(
        {"arch": arch, "ok": result.ok, "steps": [asdict(s) for s in result.steps],
         "figures": result.figures}, indent=1))
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", action="append", choices=sorted(QEMU_HANDLER), required=True)
    ap.add_argument("--work", type=Path, default=Path("/var/cache/rov-companion/arm-proof"))
    ap.add_argument("--frames", type=int, default=60, help="the replayed clip's length")
    ap.add_argument("--run-timeout", type=float, default=900.0,
                    help="seconds for the emulated service's first messages")
    a = ap.parse_args(argv)
    if os.geteuid() != 0:
        print("arm_proof: needs root (debootstrap, chroot, binfmt_misc)", file=sys.stderr)
        return 2
    for tool in ("debootstrap", "update-binfmts", "chroot"):
        if shutil.which(tool) is None:
            print(f"arm_proof: {tool} not found: apt-get install debootstrap "
                  "qemu-user-static binfmt-support", file=sys.stderr)
            return 2
    results = [prove(arch, a.work, a.frames, a.run_timeout) for arch in a.arch]
    for r in results:
        log(f"{r.arch}: {'PASSED' if r.ok else 'FAILED'} "
            + ", ".join(f"{s.name} {s.seconds:.0f} s" for s in r.steps))
        log(f"{r.arch}: {json.dumps(r.figures)}")
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
