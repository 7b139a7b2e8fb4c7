"""A simulated camera feeds only a simulator: `companion run --source synthetic` against a
real pymavlink peer that does, or does not, send SIM_STATE."""

from __future__ import annotations

import signal
import time

import pytest
from mav_peer import Peer, free_udp_port, wait_for
from service_harness import ServiceProcess

NAV = ("VISION_POSITION_DELTA", "VISION_SPEED_ESTIMATE", "DISTANCE_SENSOR")


def run_against(tmp_path, peers, peer_args: list[str], config: str, seconds: float = 5.0):
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--attitude-hz", "50", *peer_args)
    peers.append(peer)
    svc = ServiceProcess(tmp_path, "--source", "synthetic:clear", "--mavlink",
                         f"udpout:127.0.0.1:{port}", config=config)
    try:
        assert wait_for(lambda: "first frame processed" in svc.stderr, 60.0), svc.stderr
        time.sleep(seconds)
        svc.stop(signal.SIGTERM)
    finally:
        svc.stop(signal.SIGKILL)
    return peer, svc.stderr


@pytest.mark.parametrize("sim_state_hz", [0.0, 10.0])
def test_simulated_camera_refuses_an_autopilot_without_sim_state(tmp_path, peers, sim_state_hz):
    peer, stderr = run_against(
        tmp_path, peers, ["--sim-state-hz", str(sim_state_hz)],
        "[service]\nallow_simulated_on_real = false\nsimulator_wait_s = 1.0\n")
    nav = [m for m in peer.messages() if m["type"] in NAV]
    texts = [m["fields"]["text"] for m in peer.messages("STATUSTEXT")]
    # SIM_STATE is asked for on our own link (MAV_CMD_SET_MESSAGE_INTERVAL, id 108) while
    # it does not come
    asked = [m for m in peer.messages("COMMAND_LONG")
             if m["fields"]["command"] == 511 and int(m["fields"]["param1"]) == 108]
    assert bool(asked) == (sim_state_hz == 0)
    if sim_state_hz == 0:
        assert nav == []  # nothing, not even before the wait ran out
        assert any("no SIM_STATE" in t for t in texts), texts
        assert "not a simulator" in stderr and "allow_simulated_on_real" in stderr
        # and it does not claim to deliver: its health says why, its HEARTBEAT is not ACTIVE
        assert any("waiting for a simulator" in t for t in texts), texts
        ours = [m for m in peer.messages("HEARTBEAT") if m["src"][1] != 1]
        assert ours and all(m["fields"]["system_status"] != 4 for m in ours)  # 4: ACTIVE
    else:
        kinds = {m["type"] for m in nav}
        assert {"VISION_POSITION_DELTA", "DISTANCE_SENSOR"} <= kinds
        assert len([m for m in nav if m["type"] == "VISION_POSITION_DELTA"]) > 30
        assert not any("no SIM_STATE" in t for t in texts)
        assert any(t == "delivering" for t in texts), texts


def test_told_explicitly_it_feeds_a_real_autopilot(tmp_path, peers):
    config = "[service]\nallow_simulated_on_real = true\nsimulator_wait_s = 1.0\n"
    peer, stderr = run_against(tmp_path, peers, [], config)
    assert len(peer.messages("VISION_POSITION_DELTA")) > 30
    assert "not a simulator" not in stderr
