"""Real nodes in real processes over DDS, whole runs: a contact node killed and restarted mid-run,
live markers against the recorded ones, the recorder stopped or killed, replay. (Split from
test_ros.py so that the two halves run on two test processes.)"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="ROS 2 (rclpy) is installed by `make test`")

from rosnodes import Proc, node, publish_joint_states  # noqa: E402

from knee_contact.bag import TOPIC_CONTACT, TOPIC_JOINTS, read_run  # noqa: E402
from knee_contact.config import load_config  # noqa: E402


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["service", "model"])
def test_dynamics_survives_a_contact_node_restart_with_the_same_trajectory(env, tmp_path, mode):
    """SIGKILL the contact node mid-run and start a new one. Over the service the pending
    request is sent again (the service is stateless); with the model in process the run
    needs no contact node once it has the model. Either way the cycle ends exactly as an
    uninterrupted one."""
    svc, topic = f"/test_restart_{mode}/compute_loads", f"/test_restart_{mode}/model"
    import yaml

    # Part of a gait cycle: the restart falls inside the run all the same. In model mode the lean EF
    # run (half a cycle, coarse grid). Over the service a quarter cycle on the default grid (its ~700
    # requests take several seconds; the kill comes 1 s in): with the lean grid's requests (five
    # times faster) the restarted node once left every resent request unanswered for 60 s on the
    # loaded CI machine (it had logged "serving"; not reproduced alone, not understood).
    lean = SMALL_EF if mode == "model" else {"dynamics": {"cycle_s": 0.25}}
    (tmp_path / "half.yaml").write_text(yaml.safe_dump(lean))
    cfg_file = f"config_file:={tmp_path / 'half.yaml'}"
    runs = {}
    for name in ("plain", "restart"):
        c = node("contact_node", env, tmp_path / f"c_{name}.log", "backend:=ef", f"service:={svc}",
                 f"model_topic:={topic}", cfg_file)
        c.wait_for("serving")
        d = node("dynamics_node", env, tmp_path / f"d_{name}.log", f"service:={svc}", f"model_topic:={topic}",
                 f"output_bag:={tmp_path / name}", "service_timeout_s:=1.0", "service_retry_s:=60.0",
                 f"contact_mode:={mode}", cfg_file)
        if name == "restart":
            d.wait_for("integrating one")
            time.sleep(1.0 if mode == "service" else 0.2)
            c.stop(signal.SIGKILL)
            c = node("contact_node", env, tmp_path / "c_again.log", "backend:=ef", f"service:={svc}",
                     f"model_topic:={topic}", cfg_file)
        assert d.p.wait(timeout=300) == 0, d.text()
        c.stop()
        runs[name] = read_run(tmp_path / name)
    assert runs[name].info["contact_mode"] == mode
    if mode == "service":
        # The killed node's pending request was sent again. (The uninterrupted run may resend too
        # when a loaded machine answers a request later than the first 0.25 s wait: that is
        # timing, not behaviour, so it is not asserted; both runs end on the same trajectory.)
        assert "sending the request again" in (tmp_path / "d_restart.log").read_text()
        assert runs["restart"].info["service_retries"] >= 1
    else:
        assert runs["restart"].info["service_calls"] == 0
    for key in ("x", "y", "fx", "fy"):
        assert np.array_equal(getattr(runs["restart"], key), getattr(runs["plain"], key)), key


# A coarse EF grid, coarse meshes (2 mm triangles: 1/16 of the markers' points) and a
# half-second cycle: an EF run over ROS with pressure markers, lean.
SMALL_EF = {"contact": {"regions": {
    "medial": {"x_mm": [-26.0, 26.0], "z_mm": [-34.0, -8.0], "cells": [40, 40]},
    "lateral": {"x_mm": [-26.0, 26.0], "z_mm": [8.0, 34.0], "cells": [40, 40]}}},
    "geometry": {"implant": {"mesh_step_mm": 2.0}}, "dynamics": {"cycle_s": 0.5}}


@pytest.mark.slow
def test_live_markers_are_the_recorded_ones(ros, env, tmp_path):
    """dynamics_node publishes /knee/markers live (an EF run: the meshes, then the pressure
    patch at marker_rate_hz): what this process receives over DDS is, message for message, what
    recorder_node put in the bag (recorded, not made again), and both are the scene that
    scene_messages makes from the bag's own trajectory."""
    import yaml
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    from tf2_msgs.msg import TFMessage
    from visualization_msgs.msg import MarkerArray

    from knee_contact.bag import TOPIC_APPLIED, iter_raw, typestore
    from knee_contact.contact_maps import config_of_run
    from knee_contact.ros.common import RELIABLE_ALL
    from knee_contact.scene import NS_PRESSURE, SCENE_TYPES, TOPIC_MARKERS, TOPIC_TF, cdr_messages, scene_messages

    (tmp_path / "ef.yaml").write_text(yaml.safe_dump(SMALL_EF))
    cfg_file = tmp_path / "ef.yaml"
    n, ex = ros
    live: list[bytes] = []
    seen: dict[str, int] = {}
    # This process listens on every topic dynamics_node waits on, so that it can wait for two
    # subscribers (the recorder and this one) and none of the messages is published before both.
    subs = [n.create_subscription(MarkerArray, TOPIC_MARKERS, live.append, RELIABLE_ALL, raw=True)]
    for topic, mtype in ((TOPIC_JOINTS, JointState), (TOPIC_CONTACT, WrenchStamped), (TOPIC_APPLIED, WrenchStamped),
                         (TOPIC_TF, TFMessage)):
        subs.append(n.create_subscription(mtype, topic, lambda _m, t=topic: seen.__setitem__(t, seen.get(t, 0) + 1),
                                          RELIABLE_ALL, raw=True))
    svc, topic = "/test_live/compute_loads", "/test_live/model"
    c = node("contact_node", env, tmp_path / "c.log", "backend:=ef", f"config_file:={cfg_file}", f"service:={svc}",
             f"model_topic:={topic}")
    r = node("recorder_node", env, tmp_path / "r.log", f"output_bag:={tmp_path / 'bag'}")
    try:
        c.wait_for("serving")
        r.wait_for("recording to")
        d = node("dynamics_node", env, tmp_path / "d.log", f"service:={svc}", f"config_file:={cfg_file}",
                 "wait_for_subscribers:=2", f"model_topic:={topic}", "marker_rate_hz:=20.0")
        deadline = time.monotonic() + 120
        while (d.p.poll() is None or r.p.poll() is None) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert d.p.wait(timeout=10) == 0, d.text()
        assert r.p.wait(timeout=10) == 0, r.text()
        for _ in range(20):  # what DDS delivered before the publisher's acknowledgement
            ex.spin_once(timeout_sec=0.05)
    finally:
        c.stop()
        r.stop()
        for sub in subs:
            n.destroy_subscription(sub)
    assert "scene recorded as published" in r.text()  # nothing made again, nothing twice
    rec = read_run(tmp_path / "bag")
    mtype = SCENE_TYPES[TOPIC_MARKERS]
    bag = [(t_ns, data) for tp, t_ns, data, _ in iter_raw(tmp_path / "bag") if tp == TOPIC_MARKERS]
    assert rec.info["published"][TOPIC_MARKERS] == len(live) == len(bag) == rec.counts[TOPIC_MARKERS]
    assert seen[TOPIC_TF] == rec.counts[TOPIC_TF] == len(rec.t) == 501
    # The scene of the recorded trajectory, made here: the same messages, to the byte. What
    # DDS delivers is padded to a multiple of 4 bytes, and the recorder re-serialises with
    # rclpy (whose CDR differs from rosbags' in padding only): compared as rosbags writes them.
    want = cdr_messages(scene_messages(rec, config_of_run(rec, load_config(cfg_file)), 20.0, topics=(TOPIC_MARKERS,)))
    assert len(want) == 1 + 11  # the meshes, then 20 Hz over 0.5 s
    ts = typestore()

    def cdr(data: bytes) -> bytes:
        return bytes(ts.serialize_cdr(ts.deserialize_cdr(data, mtype), mtype))

    assert [t for t, _ in bag] == [t for _, _, t, _ in want]
    for got, (_, data), (_, _, _, w) in zip(live, bag, want, strict=True):
        assert got[:len(w)] == w and not any(got[len(w):])
        assert cdr(got) == cdr(data) == w
    patches = [ts.deserialize_cdr(d, mtype).markers[0] for d in live[1:]]
    assert all(m.ns == NS_PRESSURE for m in patches)
    assert sum(len(m.points) > 0 for m in patches) >= 8  # the insert in contact, coloured


def test_recorder_sigint_leaves_a_complete_readable_bag(ros, env, tmp_path):
    r = node("recorder_node", env, tmp_path / "r.log", f"output_bag:={tmp_path / 'bag'}")
    r.wait_for("recording to")
    publish_joint_states(ros, 300)
    assert r.stop(signal.SIGINT) == 0
    assert '"/knee/joint_states": 300' in r.text()
    rec = read_run(tmp_path / "bag")
    assert rec.counts[TOPIC_JOINTS] == 300
    assert np.allclose(rec.y, 0.02 + np.arange(300) * 1e-7)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (mcap,) = (tmp_path / "bag").glob("*.mcap")
    with open(mcap, "rb") as fh:
        msgs = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(msgs) == 300


def test_replay_republishes_the_bag(ros, env, tmp_path):
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from knee_contact.bag import TOPIC_APPLIED, TOPIC_CONTACT, TOPIC_INFO, write_trajectory
    from knee_contact.dynamics import Trajectory
    from knee_contact.ros.common import LATCHED, RELIABLE_ALL

    t = np.linspace(0, 0.2, 201)
    tr = Trajectory(t, 1e-3 * t, 0.02 - 1e-4 * t, 0.5 * t, t * 0, t * 0, t * 0 + 0.5, 10 * t, 1000 * t,
                    t * 0, t * 0, -1000 * t, {})
    write_trajectory(tmp_path / "bag", tr, {"backend": "test"})
    n, ex = ros
    got_js, got_cw = [], []
    s1 = n.create_subscription(JointState, TOPIC_JOINTS, lambda m: got_js.append(m.position[1]), RELIABLE_ALL)
    s2 = n.create_subscription(WrenchStamped, TOPIC_CONTACT, lambda m: got_cw.append(m.wrench.force.y),
                               RELIABLE_ALL)
    got_aw, got_info = [], []
    s3 = n.create_subscription(WrenchStamped, TOPIC_APPLIED, lambda m: got_aw.append(m), RELIABLE_ALL)
    s4 = n.create_subscription(String, TOPIC_INFO, lambda m: got_info.append(m.data), LATCHED)
    p = Proc([sys.executable, "-m", "knee_contact.cli", "replay", str(tmp_path / "bag"), "--rate", "0",
              "--wait-subscribers", "1", "--wait-topics", f"{TOPIC_JOINTS},{TOPIC_CONTACT},{TOPIC_APPLIED}"],
             env, tmp_path / "replay.log")
    try:
        deadline = time.monotonic() + 60
        while (min(len(got_js), len(got_cw), len(got_aw)) < 201 or not got_info) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert p.p.wait(timeout=60) == 0, p.text()
    finally:
        p.stop()
        for sub in (s1, s2, s3, s4):
            n.destroy_subscription(sub)
    assert np.array_equal(got_js, tr.y) and np.array_equal(got_cw, tr.fy)
    assert len(got_aw) == 201 and json.loads(got_info[0])["backend"] == "test"


def test_replay_republishes_tf_and_markers(ros, env, tmp_path):
    """A bag's 3D scene goes out as it was recorded: /tf per sample, the meshes on /knee/markers."""
    from tf2_msgs.msg import TFMessage
    from visualization_msgs.msg import MarkerArray

    from knee_contact.bag import write_trajectory
    from knee_contact.dynamics import Trajectory
    from knee_contact.geometry import load_implant
    from knee_contact.ros.common import RELIABLE_ALL
    from knee_contact.scene import FRAME_FEMUR, NS_FEMUR, TOPIC_MARKERS, TOPIC_TF, scene_messages

    t = np.linspace(0, 0.2, 201)
    tr = Trajectory(t, 1e-3 * t, 0.02 - 1e-4 * t, 0.5 * t, t * 0, t * 0, t * 0 + 0.5, 10 * t, 1000 * t,
                    t * 0, t * 0, -1000 * t, {"backend": "test"})
    cfg = load_config()
    write_trajectory(tmp_path / "bag", tr, tr.info, scene_messages(tr, cfg))
    n, ex = ros
    got_tf, got_mk = [], []
    s1 = n.create_subscription(TFMessage, TOPIC_TF, lambda m: got_tf.append(m.transforms[0]), RELIABLE_ALL)
    s2 = n.create_subscription(MarkerArray, TOPIC_MARKERS, lambda m: got_mk.append(m), RELIABLE_ALL)
    p = Proc([sys.executable, "-m", "knee_contact.cli", "replay", str(tmp_path / "bag"), "--rate", "0", "--json",
              "--wait-topics", f"{TOPIC_TF},{TOPIC_MARKERS}"], env, tmp_path / "replay.log")
    try:
        deadline = time.monotonic() + 90
        while (len(got_tf) < 201 or not got_mk) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert p.p.wait(timeout=60) == 0, p.text()
    finally:
        p.stop()
        n.destroy_subscription(s1)
        n.destroy_subscription(s2)
    assert [m.child_frame_id for m in got_tf] == [FRAME_FEMUR] * 201
    assert np.array_equal([m.transform.translation.y for m in got_tf], tr.y)
    femur = next(m for m in got_mk[0].markers if m.ns == NS_FEMUR)
    assert len(femur.points) == 3 * len(load_implant(cfg.geometry).meshes()[0].faces)
    assert femur.header.frame_id == FRAME_FEMUR


def test_replay_waits_for_any_topic_or_the_named_ones(ros, env, tmp_path, cli):
    """One subscriber on one topic (as `ros2 topic echo /knee/joint_states`) starts a replay."""
    from sensor_msgs.msg import JointState

    from knee_contact.bag import write_trajectory
    from knee_contact.dynamics import Trajectory
    from knee_contact.ros.common import RELIABLE_ALL

    t = np.linspace(0, 0.05, 51)
    tr = Trajectory(t, 0 * t, 0.02 - 1e-4 * t, 0 * t, 0 * t, 0 * t, 0 * t, 0 * t, 1000 * t, 0 * t, 0 * t, 0 * t, {})
    write_trajectory(tmp_path / "bag", tr, {"backend": "test"})
    cfg = tmp_path / "c.yaml"
    cfg.write_text("ros:\n  startup_timeout_s: 20\n")
    n, ex = ros
    got = []
    sub = n.create_subscription(JointState, TOPIC_JOINTS, lambda m: got.append(m.position[1]), RELIABLE_ALL)
    with open(tmp_path / "out.json", "w") as out, open(tmp_path / "err.log", "w") as err:
        p = subprocess.Popen([sys.executable, "-m", "knee_contact.cli", "replay", str(tmp_path / "bag"), "--rate",
                              "0", "--wait-subscribers", "1", "--config", str(cfg), "--json"],
                             stdout=out, stderr=err, env=env, stdin=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 30
            while len(got) < 51 and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.05)
            assert p.wait(timeout=30) == 0, (tmp_path / "err.log").read_text()
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    try:
        assert np.array_equal(got, tr.y)
        res = json.loads((tmp_path / "out.json").read_text())  # stdout is the JSON alone
        assert res["published"][TOPIC_JOINTS] == 51 and res["waited_for"]["topics"] == "any"
        # Named topics: nobody listens on the contact wrench, so the replay gives up (exit 5).
        cfg.write_text("ros:\n  startup_timeout_s: 1.5\n")
        r = cli("replay", str(tmp_path / "bag"), "--wait-subscribers", "1", "--wait-topics", TOPIC_CONTACT,
                "--config", str(cfg))
        assert r.code == 5 and f"on each of {TOPIC_CONTACT} after 1.5 s" in r.err, r.err
        r = cli("replay", str(tmp_path / "bag"), "--wait-topics", "/knee/nope")
        assert r.code == 2 and "'/knee/nope' is not a topic of bag" in r.err, r.err
    finally:
        n.destroy_subscription(sub)


def test_recorder_sigkill_then_bag_recover_reads_every_flushed_message(ros, env, tmp_path, cli):
    from knee_contact.bag import BagError

    r = node("recorder_node", env, tmp_path / "r.log", f"output_bag:={tmp_path / 'bag'}")
    r.wait_for("recording to")
    publish_joint_states(ros, 250)
    time.sleep(1.0)  # the acks came from DDS; give the recorder's loop time to take the last ones
    assert r.stop(signal.SIGKILL) == -signal.SIGKILL
    assert not (tmp_path / "bag" / "metadata.yaml").exists()  # the writer never finished
    with pytest.raises(BagError):
        read_run(tmp_path / "bag")
    res = cli("bag-recover", str(tmp_path / "bag"), "--json")
    assert res.code == 0, res.err
    assert res.json()["messages"] == {TOPIC_JOINTS: 250}
    rec = read_run(tmp_path / "bag-recovered")
    assert rec.counts[TOPIC_JOINTS] == 250
    assert np.allclose(rec.y, 0.02 + np.arange(250) * 1e-7)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (mcap,) = (tmp_path / "bag-recovered").glob("*.mcap")
    with open(mcap, "rb") as fh:
        assert len(list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())) == 250
    # The damaged bag is left untouched, and recovering again refuses to overwrite.
    assert cli("bag-recover", str(tmp_path / "bag")).code == 2
