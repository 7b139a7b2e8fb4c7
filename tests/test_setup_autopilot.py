"""`companion setup-autopilot` against the pymavlink peer's parameter table."""

from __future__ import annotations

import io
import json

import pytest
from mav_peer import Peer, free_udp_port

from mavlink_bridge import setup_autopilot
from mavlink_bridge.setup_autopilot import read_parm

INT8, INT16, REAL32 = 2, 4, 9
# An ArduSub 4.6-like table: RNGFND1_MIN/MAX in metres, no RNGFND1_MIN_CM; VISO_DELAY_MS
# left out to play a firmware that lacks it.
TABLE = {
    "RNGFND1_TYPE": [0, INT8], "RNGFND1_ORIENT": [25, INT8], "RNGFND1_MIN": [0.2, REAL32],
    "RNGFND1_MAX": [7.0, REAL32], "VISO_TYPE": [0, INT8], "EK3_SRC1_POSXY": [3, INT8],
    "EK3_SRC1_VELXY": [3, INT8], "EK3_SRC1_POSZ": [1, INT8], "EK3_SRC1_VELZ": [3, INT8],
    "EK3_SRC1_YAW": [1, INT8], "SYSID_THISMAV": [1, INT16],
    # SITL's sub.parm P 5 and POSXY_P 2.5, ArduSub's FF 0 and I 0.5
    "PSC_VELXY_P": [5.0, REAL32], "PSC_VELXY_FF": [0.0, REAL32], "PSC_VELXY_I": [0.5, REAL32],
    "PSC_POSXY_P": [2.5, REAL32],
}
FAST = ["--timeout", "0.3", "--retries", "2", "--wait", "5"]


@pytest.fixture
def autopilot(tmp_path):
    table = tmp_path / "table.json"
    table.write_text(json.dumps(TABLE))
    state = tmp_path / "state.json"
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--params", str(table),
                "--param-state", str(state), "--hb-hz", "5")
    yield f"udpout:127.0.0.1:{port}", peer, lambda: json.loads(state.read_text())
    peer.stop()


def test_set_verify_restore_round_trip(tmp_path, autopilot, capsys):
    conn, peer, params = autopilot
    saved = tmp_path / "before.parm"
    rc = setup_autopilot.main(["--mavlink", conn, "--yes", "--save", str(saved),
                               "--latency-ms", "80", "--range-m", "0.25", "2.5", *FAST])
    out = capsys.readouterr().out
    assert rc == 2  # done, but VISO_DELAY_MS is missing
    assert "VISO_DELAY_MS: not on this autopilot" in out
    for line in ("RNGFND1_TYPE 0 → 10", "RNGFND1_MIN 0.2 → 0.25", "RNGFND1_MAX 7 → 2.5",
                 "VISO_TYPE 0 → 1", "EK3_SRC1_POSXY 3 → 6", "EK3_SRC1_VELXY 3 → 6",
                 "EK3_SRC1_VELZ 3 → 0", "RNGFND1_ORIENT 25 (unchanged)",
                 "PSC_VELXY_FF 0 → 4", "PSC_VELXY_I 0.5 → 2", "PSC_POSXY_P 2.5 → 1.389"):
        assert line in out
    assert "Reboot the autopilot for these to take effect: RNGFND1_TYPE, VISO_TYPE" in out
    now = params()
    assert {k: now[k][0] for k in ("RNGFND1_TYPE", "VISO_TYPE", "EK3_SRC1_POSXY",
                                   "EK3_SRC1_VELXY", "EK3_SRC1_VELZ")} == {
        "RNGFND1_TYPE": 10, "VISO_TYPE": 1, "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 6,
        "EK3_SRC1_VELZ": 0}
    assert now["RNGFND1_MIN"][0] == pytest.approx(0.25) and now["RNGFND1_MAX"][0] == 2.5
    assert (now["PSC_VELXY_FF"][0], now["PSC_VELXY_I"][0]) == (4.0, 2.0)
    # the position loop's stiffness (VELXY_P + FF) x POSXY_P kept: 5 x 2.5 = 9 x 1.389
    assert (5.0 + 4.0) * now["PSC_POSXY_P"][0] == pytest.approx(5.0 * 2.5, rel=1e-3)
    assert "PSC_VELXY_FF" not in out.split("Reboot the autopilot")[1]  # live, no reboot
    old = read_parm(saved)
    assert old["RNGFND1_TYPE"] == 0 and old["RNGFND1_MAX"] == 7.0 and "VISO_DELAY_MS" not in old
    assert (old["PSC_VELXY_FF"], old["PSC_VELXY_I"], old["PSC_POSXY_P"]) == (0.0, 0.5, 2.5)
    # a second run finds nothing to change (the scaling is from the values now)
    rc = setup_autopilot.main(["--mavlink", conn, "--yes", "--latency-ms", "80",
                               "--range-m", "0.25", "2.5", *FAST])
    assert "PSC_POSXY_P 1.389 (unchanged)" in capsys.readouterr().out
    # PARAM_SET reused the param_type the autopilot reported
    sets = {m["fields"]["param_id"]: m["fields"]["param_type"] for m in peer.messages("PARAM_SET")}
    assert sets["RNGFND1_TYPE"] == INT8 and sets["RNGFND1_MIN"] == REAL32
    # never as system 255: ArduSub would take us for its GCS and failsafe when we leave
    assert all(m["src"][0] != 255 for m in peer.messages())
    assert {tuple(m["src"]) for m in peer.messages("PARAM_SET")} == {(1, 197)}

    rc = setup_autopilot.main(["--mavlink", conn, "--restore", str(saved), "--yes", *FAST])
    assert rc == 0
    assert {k: v[0] for k, v in params().items()} == pytest.approx(
        {k: v[0] for k, v in TABLE.items()})


def test_velocity_loop_values_given_or_left_alone(autopilot, capsys, tmp_path):
    conn, peer, params = autopilot
    rc = setup_autopilot.main(["--mavlink", conn, "--yes", "--save", str(tmp_path / "a.parm"),
                               "--velxy-ff", "3.5", "--velxy-i", "-1", *FAST])
    out = capsys.readouterr().out
    assert rc == 2, out
    assert "PSC_VELXY_FF 0 → 3.5 written" in out and "PSC_VELXY_I " not in out
    sets = [m["fields"]["param_id"] for m in peer.messages("PARAM_SET")]
    assert "PSC_VELXY_FF" in sets and "PSC_VELXY_I" not in sets
    assert params()["PSC_VELXY_FF"][0] == 3.5 and params()["PSC_VELXY_I"][0] == 0.5
    assert params()["PSC_POSXY_P"][0] == pytest.approx(2.5 * 5.0 / 8.5, abs=1e-3)
    setup_autopilot.main(["--mavlink", conn, "--yes", "--velxy-ff", "-1", "--velxy-i", "-1",
                          *FAST])
    assert "PSC_" not in capsys.readouterr().out  # negative: the loop left alone


@pytest.mark.parametrize("answer", ["n\n", ""])  # "no", and no stdin at all (EOF)
def test_no_write_unless_confirmed(autopilot, monkeypatch, capsys, answer, tmp_path):
    conn, peer, params = autopilot
    monkeypatch.setattr("sys.stdin", io.StringIO(answer))
    monkeypatch.chdir(tmp_path)
    rc = setup_autopilot.main(["--mavlink", conn, *FAST])
    assert rc == 1 and "Nothing written." in capsys.readouterr().out
    assert peer.messages("PARAM_SET") == []
    assert params() == TABLE
    assert not list(tmp_path.glob("autopilot-params-*.parm"))


def test_no_autopilot_is_reported(capsys):
    rc = setup_autopilot.main(["--mavlink", f"udpout:127.0.0.1:{free_udp_port()}",
                               "--wait", "0.5"])
    assert rc == 4 and "no autopilot HEARTBEAT" in capsys.readouterr().out


def _signing_peer(tmp_path, *extra):
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--hb-hz", "5", *extra)
    return f"udpout:127.0.0.1:{port}", peer


def test_signing_installs_the_key_on_the_autopilot_and_in_the_config(tmp_path, capsys):
    import os
    import stat
    import time

    from mav_peer import wait_for
    from pymavlink import mavutil

    from companion.config import load_config
    from mavlink_bridge.link import Link

    conn, peer = _signing_peer(tmp_path, "--accept-setup-signing")
    keyfile, cfg = tmp_path / "keys" / "signing.key", tmp_path / "companion.toml"
    cfg.write_text("# the vehicle's settings\n[service]\nstatus_interval_s = 2.0\n")
    try:
        rc = setup_autopilot.main(["--mavlink", conn, "--signing", str(keyfile),
                                   "--config", str(cfg), "--wait", "5"])
        out = capsys.readouterr().out
        assert rc == 0, out
        key = bytes.fromhex(keyfile.read_text().strip())
        assert len(key) == 32 and stat.S_IMODE(os.stat(keyfile).st_mode) == 0o600
        setup = peer.messages("SETUP_SIGNING")
        assert len(setup) == 1 and bytes(setup[0]["fields"]["secret_key"]) == key
        assert (setup[0]["fields"]["target_system"], setup[0]["fields"]["target_component"]) \
            == (1, 1)
        assert setup[0]["fields"]["initial_timestamp"] > 11 * 365 * 86400 * 1e5  # after 2026
        config = load_config(cfg)
        assert config.mavlink.signing_key_file == str(keyfile.resolve())
        assert config.service.status_interval_s == 2.0  # the rest of the file kept
        # The vehicle now refuses an unsigned sender and counts it ...
        plain = mavutil.mavlink_connection(conn, source_system=1, source_component=191)
        for _ in range(5):
            plain.mav.heartbeat_send(18, 8, 0, 0, 0)
            time.sleep(0.02)
        assert wait_for(lambda: len(peer.messages("REFUSED_UNSIGNED")) >= 5, 3.0)
        plain.close()
        # ... and talks with the companion's signed link, both ways verified.
        link = Link(conn, source_system=1, source_component=197, signing_key=key)
        got = []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not got:
            link.ensure_open(time.monotonic())
            link.send(setup_autopilot.messages.heartbeat(4))
            got = [m for m in link.wait(0.2) if m.get_type() == "HEARTBEAT"]
        link.close()
        assert got and all(m.get_signed() for m in got)
        ours = [m for m in peer.messages("HEARTBEAT") if m["src"] == [1, 197]]
        assert ours and ours[-1]["verified"]
    finally:
        peer.stop()


def test_signing_not_confirmed_leaves_the_config_alone(tmp_path, capsys):
    conn, peer = _signing_peer(tmp_path)  # an autopilot that ignores SETUP_SIGNING
    keyfile, cfg = tmp_path / "signing.key", tmp_path / "companion.toml"
    cfg.write_text("[mavlink]\nsigning_key_file = \"\"\n")
    try:
        rc = setup_autopilot.main(["--mavlink", conn, "--signing", str(keyfile),
                                   "--config", str(cfg), "--wait", "2"])
    finally:
        peer.stop()
    assert rc == 3
    assert "no signed HEARTBEAT" in capsys.readouterr().out
    assert cfg.read_text() == "[mavlink]\nsigning_key_file = \"\"\n"
    assert len(bytes.fromhex(keyfile.read_text().strip())) == 32  # kept for the next try


def test_reboot_after_writing_and_wait_for_the_autopilot(tmp_path, autopilot, capsys):
    conn, peer, params = autopilot
    rc = setup_autopilot.main(["--mavlink", conn, "--yes", "--save", str(tmp_path / "b.parm"),
                               "--messages", "odometry", "--reboot", "--reboot-wait", "15",
                               *FAST])
    out = capsys.readouterr().out
    assert rc == 2, out  # VISO_DELAY_MS missing, the rest written
    assert params()["EK3_SRC1_POSXY"][0] == 0  # the body-odometry set
    reboots = [m for m in peer.messages("COMMAND_LONG") if m["fields"]["command"] == 246]
    assert len(reboots) == 1 and reboots[0]["fields"]["param1"] == 1
    back = float(out.split("Autopilot back after ")[1].split(" s")[0])
    assert 2.0 <= back <= 6.0, out  # the peer stays silent 2.5 s
    assert "Reboot the autopilot for these" not in out
