"""Six DOF over ROS: ComputeWrench, and six-DOF runs of dynamics_node recorded by recorder_node.

Real nodes in real processes over DDS, as in test_ros.py (whose processes these tests
share; the domain and the env/ros fixtures are conftest.py's), on a coarse EF grid (50 x 50
cells per region: its six-DOF half cycle takes 2.9 s CPU, where 40 x 40 cells, rougher, took the
integrator 3541 evaluations and 6.8 s).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 (rclpy) is installed by `make test`")

from rosnodes import Proc, node

from knee_contact.bag import TOPIC_APPLIED, TOPIC_CONTACT, TOPIC_JOINTS, read_run, region_topic
from knee_contact.config import load_config
from knee_contact.scene import TOPIC_TF

# A half-second cycle (501 samples) keeps the two runs lean; the motion stays quasi-static.
SMALL6 = {"contact": {"regions": {
    "medial": {"x_mm": [-26.0, 26.0], "z_mm": [-34.0, -8.0], "cells": [50, 50]},
    "lateral": {"x_mm": [-26.0, 26.0], "z_mm": [8.0, 34.0], "cells": [50, 50]}}},
    "dynamics": {"cycle_s": 0.5}}
SAMPLES = 501
REGIONS = ("medial", "lateral")


@pytest.fixture(scope="module")
def small6(tmp_path_factory):
    import yaml

    from knee_contact.ef import ef_model_from_config

    d = tmp_path_factory.mktemp("small6")
    (d / "small6.yaml").write_text(yaml.safe_dump(SMALL6))
    cfg = load_config(d / "small6.yaml")
    return cfg, d / "small6.yaml", ef_model_from_config(cfg)


def random_poses(n: int, seed: int) -> np.ndarray:
    """(n, 6) poses near contact, off the plane in every coordinate."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-3e-3, 3e-3, n), rng.uniform(0.0196, 0.0204, n), rng.uniform(-1e-3, 1e-3, n),
                     np.radians(rng.uniform(0, 60, n)), np.radians(rng.uniform(-2, 2, n)),
                     np.radians(rng.uniform(-5, 5, n))], axis=1)


def client6(ros, svc: str, timeout: float = 30.0):
    from knee_contact.ros.client import LoadsClient

    c = LoadsClient(ros[0], "/unused/compute_loads", timeout_s=timeout, retry_s=timeout, service6=svc)
    assert c.wait(timeout, dof=6), f"{svc} not discovered"
    return c


def test_compute_wrench_equals_the_in_process_ef_to_the_bit(ros, env, small6, tmp_path):
    from knee_contact_interfaces.srv import ComputeWrench

    _, cfg_file, model = small6
    svc = "/test6_ef/compute_wrench"
    p = node("contact_node", env, tmp_path / "c.log", "backend:=ef", f"config_file:={cfg_file}",
             f"service6:={svc}", "service:=/test6_ef/compute_loads")
    try:
        p.wait_for("serving")
        client = client6(ros, svc)
        q = random_poses(24, seed=61)
        out = client.wrench(q)
        names = tuple(model.grid.names)  # the configuration's order (the YAML's: sorted)
        assert sorted(names) == sorted(REGIONS)
        assert out["region_names"] == names and out["in_domain"].tolist() == [True] * 24
        in_contact = 0
        for i, qi in enumerate(q):
            w = model.wrench(tuple(qi), jacobian=True, detail=True)
            assert np.array_equal(out["wrench"][i], np.concatenate([w.force, w.moment])), i
            assert np.array_equal(out["jacobian"][i], w.jacobian), i
            assert (out["contact_area"][i], out["peak_pressure"][i], out["max_penetration"][i]) == (
                w.contact_area, w.peak_pressure, w.max_penetration)
            for k, name in enumerate(names):
                rw = w.regions[name]
                assert np.array_equal(out["region_wrench"][i, k], np.concatenate([rw.force, rw.moment]))
                assert np.array_equal(out["region_jacobian"][i, k], rw.jacobian)
                assert np.array_equal(out["center_of_pressure"][i, k], rw.center_of_pressure, equal_nan=True)
                assert out["region_contact_area"][i, k] == rw.contact_area
                assert out["region_peak_pressure"][i, k] == rw.peak_pressure
            in_contact += w.force[1] > 0
        assert in_contact >= 12  # the poses test loads, not only empty contacts
        # In requests of 10 poses (3 of them): the same arrays.
        client.WRENCH_CHUNK = 10
        chunked = client.wrench(q)
        assert chunked.keys() == out.keys() and chunked["region_names"] == names
        for k, v in out.items():
            if k != "region_names":
                assert np.array_equal(chunked[k], v, equal_nan=True), k
        # Without Jacobians and regions: the same totals, and nothing else.
        lean = client.wrench(q, jacobian=False, regions=False)
        assert np.array_equal(lean["wrench"], out["wrench"]) and lean["region_names"] == ()
        assert not {"jacobian", "region_wrench", "region_jacobian", "center_of_pressure"} & set(lean)
        # The flat layout the .srv states: wrench [6 i + j], jacobian [36 i + 6 j + k],
        # region wrench [6 (R i + r) + j].
        raw = client.call(ComputeWrench.Request(x_t=q[:, 0].tolist(), y_t=q[:, 1].tolist(), z_t=q[:, 2].tolist(),
                                                flexion=q[:, 3].tolist(), adduction=q[:, 4].tolist(),
                                                rotation=q[:, 5].tolist()), client.six)
        i, j, k, r = 5, 1, 4, 1
        w = model.wrench(tuple(q[i]), jacobian=True, detail=True)
        assert raw.wrench[6 * i + j] == w.force[j] and raw.jacobian[36 * i + 6 * j + k] == w.jacobian[j, k]
        assert raw.region_wrench[6 * (2 * i + r) + 3 + 2] == w.regions[names[r]].moment[2]
    finally:
        assert p.stop() == 0


def test_bad_wrench_requests_are_refused_and_the_node_keeps_serving(ros, env, small6, tmp_path):
    from knee_contact.ros.client import ServiceError

    _, cfg_file, model = small6
    svc = "/test6_bad/compute_wrench"
    p = node("contact_node", env, tmp_path / "c.log", "backend:=ef", f"config_file:={cfg_file}",
             f"service6:={svc}", "service:=/test6_bad/compute_loads", "max_batch:=8")
    try:
        p.wait_for("serving")
        client = client6(ros, svc)
        good = random_poses(3, seed=5)
        nan = good.copy()
        nan[1, 0] = math.nan
        abducted = good.copy()
        abducted[2, 4] = math.radians(25.0)
        cases = [(nan, "x_t[1] = nan is not a finite number"),
                 (abducted, "adduction[2] = 0.436332 rad is outside contact.pose_limits [-0.174533, 0.174533] rad"),
                 (np.zeros((0, 6)), "empty request"),
                 (np.repeat(good, 3, axis=0), "9 poses exceed the maximum batch of 8")]
        for q, why in cases:
            with pytest.raises(ServiceError, match="refused a request") as e:
                client.wrench(q)
            assert why in str(e.value) and "\n" not in str(e.value), (why, str(e.value))
        # Unequal lengths cannot come from an (n, 6) array: a raw request.
        from knee_contact_interfaces.srv import ComputeWrench

        r = client.call(ComputeWrench.Request(x_t=[0.0, 0.0], y_t=[0.02], z_t=[0.0], flexion=[0.5],
                                              adduction=[0.0], rotation=[0.0]), client.six)
        assert not r.success and "must have equal lengths, got 2, 1, 1, 1, 1, 1" in r.message, r.message
        assert p.p.poll() is None
        out = client.wrench(good)  # still serving, and right
        assert np.array_equal(out["wrench"][0], np.concatenate([model.wrench(tuple(good[0])).force,
                                                                model.wrench(tuple(good[0])).moment]))
        assert "refused" in p.text()
    finally:
        assert p.stop() == 0


def six_dof_run(env, tmp_path, cfg_file, mode: str, *extra: str):
    """contact_node (EF), recorder_node and dynamics_node dof 6 in ``mode`` (and ``extra``
    parameters): the recorded bag."""
    svc, svc6, topic = (f"/test6_run_{mode}/compute_loads", f"/test6_run_{mode}/compute_wrench",
                        f"/test6_run_{mode}/model")
    c = node("contact_node", env, tmp_path / "c.log", "backend:=ef", f"config_file:={cfg_file}",
             f"service:={svc}", f"service6:={svc6}", f"model_topic:={topic}")
    r = node("recorder_node", env, tmp_path / "r.log", f"output_bag:={tmp_path / 'bag'}")
    try:
        c.wait_for("serving")
        r.wait_for("recording to")
        d = node("dynamics_node", env, tmp_path / "d.log", f"service:={svc}", f"service6:={svc6}",
                 f"config_file:={cfg_file}", "wait_for_subscribers:=1", f"model_topic:={topic}",
                 f"contact_mode:={mode}", "dof:=6", *extra)
        assert d.p.wait(timeout=240) == 0, d.text()
        assert r.p.wait(timeout=120) == 0, r.text()
        assert "6-DOF cycle" in d.text()
    finally:
        c.stop()
        r.stop()
    return read_run(tmp_path / "bag")


def check_recorded(rec) -> None:
    """Every message published is in the bag, on every topic, the region topics and /tf included."""
    published = rec.info["published"]
    topics = {TOPIC_JOINTS, TOPIC_CONTACT, TOPIC_APPLIED, TOPIC_TF, *map(region_topic, REGIONS)}
    assert topics <= set(published), published
    for name, n in published.items():
        if name == "/knee/wear":  # one summary of the cycle
            assert rec.counts[name] == n == 1 and rec.wear is not None
        elif name not in ("/clock", "/knee/markers"):
            assert rec.counts[name] == n == SAMPLES, (name, rec.counts)
    # dynamics_node's live scene, recorded: the meshes, then (EF) the pressure at 50 Hz over 0.5 s.
    patches = 26 if rec.info["backend"] == "ef" else 0
    assert rec.counts["/knee/markers"] == published["/knee/markers"] == 1 + patches


def check_tf(path, traj) -> None:
    """The bag's live /tf is the scene's transform at every output pose of ``traj``."""
    from knee_contact.bag import iter_raw, typestore
    from knee_contact.scene import transform_message

    ts = typestore()
    got = [ts.deserialize_cdr(d, m) for topic, _, d, m in iter_raw(path) if topic == TOPIC_TF]
    q6 = traj.pose()
    assert len(got) == len(q6)
    for i in (0, 125, 250, SAMPLES - 1):
        want = transform_message(float(traj.t[i]), q6[i, 0], q6[i, 1], q6[i, 3], q6[i, 2], q6[i, 4], q6[i, 5])
        for a, b in zip(got[i].transforms, want.transforms, strict=True):
            assert (a.header.frame_id, a.child_frame_id) == (b.header.frame_id, b.child_frame_id)
            ta, tb = a.transform, b.transform
            assert abs((a.header.stamp.sec + a.header.stamp.nanosec * 1e-9) - float(traj.t[i])) < 1e-9
            assert np.allclose([ta.translation.x, ta.translation.y, ta.translation.z, ta.rotation.x, ta.rotation.y,
                                ta.rotation.z, ta.rotation.w],
                               [tb.translation.x, tb.translation.y, tb.translation.z, tb.rotation.x, tb.rotation.y,
                                tb.rotation.z, tb.rotation.w], rtol=0, atol=1e-9)
    assert np.ptp([m.transforms[0].transform.rotation.y for m in got]) > 0  # the IE rotation moves


@pytest.mark.slow
def test_six_dof_run_over_ros_model_mode_is_recorded_and_matches_in_process(env, tmp_path, small6):
    from knee_contact.backends import insert_width, make_backend, run_gait
    from knee_contact.dynamics import simulate
    from knee_contact.wear import run_wear

    _, cfg_file, model = small6
    rec = six_dof_run(env, tmp_path, cfg_file, "model", "wear:=true")
    assert rec.info["contact_mode"] == "model" and rec.info["dof"] == 6 and rec.info["service_calls"] == 0
    check_recorded(rec)
    # The wear published on /knee/wear is the wear of the recorded poses.
    cfg = load_config(cfg_file)
    assert rec.wear["volume_mm3_per_mc"] == pytest.approx(run_wear(model, rec, cfg.wear).volume * 1e15, rel=1e-9)
    assert rec.wear["volume_mm3_per_mc"] > 0 and set(rec.wear["regions"]) == set(REGIONS)
    cfg6 = load_config(cfg_file, overrides={"dynamics": {"dof": 6}})
    traj = simulate(make_backend(cfg6, "ef"), run_gait(cfg6), cfg6.dynamics, insert_width(cfg6))
    assert rec.dof == 6
    for key in ("x", "y", "z_t", "adduction", "rotation"):
        assert np.max(np.abs(getattr(rec, key) - getattr(traj, key))) <= 1e-9, key
    assert np.max(np.abs(rec.fy - traj.fy)) <= 1e-3
    for name in REGIONS:
        assert np.max(np.abs(rec.regions[name] - traj.regions[name])) <= 1e-3, name
    assert np.ptp(rec.adduction) > 0 and np.ptp(rec.rotation) > 0  # the cycle is not planar
    check_tf(rec_path := tmp_path / "bag", traj)
    assert rec_path.is_dir()


@pytest.mark.slow
def test_six_dof_run_over_ros_service_mode_matches_in_process(env, tmp_path, small6):
    """One ComputeWrench request per evaluation: from the start state the ROS run recorded,
    the in-process cycle is the recorded one to round-off."""
    from knee_contact.backends import insert_width, make_backend, run_gait
    from knee_contact.dynamics import GaitSimulation

    _, cfg_file, _ = small6
    rec = six_dof_run(env, tmp_path, cfg_file, "service")
    assert rec.info["contact_mode"] == "service" and rec.info["service_calls"] > SAMPLES
    check_recorded(rec)
    cfg6 = load_config(cfg_file, overrides={"dynamics": {"dof": 6}})
    start = rec.info["initial_state"]
    sim = GaitSimulation(make_backend(cfg6, "ef"), run_gait(cfg6), cfg6.dynamics, insert_width(cfg6))
    s0 = [start[c] for c in sim.free] + [0.0] * sim.nf
    same = sim.run(s0)
    for key in ("x", "y", "z_t", "adduction", "rotation"):
        assert np.max(np.abs(getattr(rec, key) - getattr(same, key))) <= 1e-12, key
    for name in REGIONS:
        assert np.max(np.abs(rec.regions[name] - same.regions[name])) <= 1e-6, name
    # Its own equilibrium (Newton in process, safeguarded Newton over the service) is the same one.
    own = GaitSimulation(make_backend(cfg6, "ef"), run_gait(cfg6), cfg6.dynamics, insert_width(cfg6)).equilibrium()
    assert np.max(np.abs(own - np.array([start[c] for c in sim.free]))) < 1e-9
    check_tf(tmp_path / "bag", same)


def test_replay_republishes_a_six_dof_bag(ros, env, tmp_path):
    """Region wrench topics and /tf of a six-DOF bag go out as they were written."""
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    from tf2_msgs.msg import TFMessage

    from knee_contact.bag import write_trajectory
    from knee_contact.dynamics import Trajectory
    from knee_contact.pose import POSE6
    from knee_contact.ros.common import RELIABLE_ALL
    from knee_contact.scene import transform_message

    t = np.linspace(0, 0.1, 101)
    z = 0 * t
    regions = {"medial": np.stack([t, 600 + t, z, z, z, -t], axis=1), "lateral": np.stack([-t, 400 + t, z, t, z, z],
                                                                                           axis=1)}
    tr = Trajectory(t, 1e-3 * t, 0.02 - 1e-4 * t, 0.5 * t, z, z, z + 0.5, z, 1000 + 2 * t, -t, z, -1000 + z,
                    {"backend": "test", "dof": 6}, z_t=1e-4 * t, adduction=0.01 * t, rotation=-0.02 * t, fz=z,
                    mx=z, my=0.1 * t, applied_ie=z, regions=regions, extra_rates=np.zeros((101, 3)))
    tf = [(TOPIC_TF, "tf2_msgs/msg/TFMessage", round(float(ti) * 1e9),
           transform_message(float(ti), *q[:2], q[3], q[2], q[4], q[5])) for ti, q in zip(t, tr.pose(), strict=True)]
    write_trajectory(tmp_path / "bag", tr, tr.info, tf)
    n, ex = ros
    got: dict[str, list] = {"js": [], "medial": [], "lateral": [], "tf": []}
    subs = [n.create_subscription(JointState, TOPIC_JOINTS, got["js"].append, RELIABLE_ALL),
            n.create_subscription(TFMessage, TOPIC_TF, got["tf"].append, RELIABLE_ALL)]
    subs += [n.create_subscription(WrenchStamped, region_topic(r), got[r].append, RELIABLE_ALL) for r in REGIONS]
    p = Proc([sys.executable, "-m", "knee_contact.cli", "replay", str(tmp_path / "bag"), "--rate", "0",
              "--wait-topics", f"{TOPIC_JOINTS},{TOPIC_TF},{region_topic('medial')},{region_topic('lateral')}"],
             env, tmp_path / "replay.log")
    try:
        deadline = time.monotonic() + 60
        while min(map(len, got.values())) < 101 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert p.p.wait(timeout=60) == 0, p.text()
    finally:
        p.stop()
        for s in subs:
            n.destroy_subscription(s)
    assert list(got["js"][0].name) == list(POSE6)
    assert np.array_equal([m.position[4] for m in got["js"]], tr.adduction)
    for r in REGIONS:
        assert np.array_equal([m.wrench.force.y for m in got[r]], regions[r][:, 1]), r
    assert np.array_equal([m.transforms[0].transform.translation.z for m in got["tf"]], tr.z_t)


def test_live_messages_are_the_bag_layout_field_for_field():
    """What dynamics_node publishes for a sample (and its /tf), six-DOF or planar, is, field for
    field, what an in-process bag stores for it: its CDR bytes read by rosbags and written again
    are the bag's bytes (rclpy's own bytes differ in their alignment padding only)."""
    from rclpy.serialization import serialize_message

    from knee_contact.bag import JOINTS, TYPES, Sample, make_messages, typestore
    from knee_contact.ros.convert import sample_messages, tf_message
    from knee_contact.scene import SCENE_TYPES, transform_message

    rng = np.random.default_rng(8)
    s = Sample(0.123456789, rng.normal(size=6), rng.normal(size=6), rng.normal(size=6), rng.normal(size=6),
               {"medial": rng.normal(size=6), "lateral": rng.normal(size=6)})
    ts = typestore()

    def again(msg, msgtype: str) -> bytes:
        return bytes(ts.serialize_cdr(ts.deserialize_cdr(serialize_message(msg), msgtype), msgtype))

    for dof, topics in ((6, 5), (3, 3)):
        s.dof = dof
        _, live = sample_messages(s)
        stored = make_messages(s)
        assert live.keys() == stored.keys() and len(live) == topics, dof
        for topic, msg in live.items():
            msgtype = TYPES.get(topic, TYPES[TOPIC_CONTACT])
            assert again(msg, msgtype) == bytes(ts.serialize_cdr(stored[topic], msgtype)), (dof, topic)
    # the planar messages: the plane's coordinates and load components, nothing else
    js, cw = live[TOPIC_JOINTS], live[TOPIC_CONTACT]
    assert list(js.name) == list(JOINTS) and list(js.position) == list(s.q[[0, 1, 3]])
    assert list(js.effort) == list(s.wrench[[0, 1, 5]])
    assert (cw.wrench.force.z, cw.wrench.torque.x, cw.wrench.torque.y) == (0.0, 0.0, 0.0)
    q = s.q
    tf = transform_message(s.t, q[0], q[1], q[3], q[2], q[4], q[5])
    assert again(tf_message(s.t, q), SCENE_TYPES[TOPIC_TF]) == bytes(ts.serialize_cdr(tf, SCENE_TYPES[TOPIC_TF]))
