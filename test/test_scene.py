"""/tf and /knee/markers in a run's bag, read back with the mcap reader (and rosbags):
meshes with the exported STL's triangles, frames, the pose in /tf, EF pressure colours."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from knee_contact.bag import iter_raw, read_run, typestore
from knee_contact.config import load_config
from knee_contact.ef import ef_model_from_config
from knee_contact.geometry import load_implant
from knee_contact.pose import planar
from knee_contact.scene import FRAME_FEMUR, NS_FEMUR, NS_INSERT, NS_PRESSURE, TOPIC_MARKERS, TOPIC_TF, PressurePatch

EXE = str(Path(sys.executable).parent / "knee-contact")


def _cli(*args: str) -> None:
    r = subprocess.run([EXE, *args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def bags(tmp_path_factory, small_scene_model):
    """EF and Kriging runs of the small configuration by the installed CLI, and its STL export (the
    model built in process, conftest's small_scene_model: the build command has its own tests)."""
    d = tmp_path_factory.mktemp("scene")
    cfg, model = small_scene_model  # conftest's SMALL_SCENE as a YAML file, and its model
    _cli("simulate", "--backend", "ef", "--config", str(cfg), "--out", str(d / "ef"))
    _cli("simulate", "--backend", "kriging", "--model", str(model), "--config", str(cfg), "--out", str(d / "kriging"))
    _cli("export-geometry", "--config", str(cfg), "--out", str(d / "stl"))
    return d, load_config(cfg)


def _read(bag: Path, topics: list[str]):
    """(topic, log time ns, decoded message) with the mcap reader and mcap-ros2-support."""
    (path,) = bag.glob("*.mcap")
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [(ch.topic, msg.log_time, dec)
                for _, ch, msg, dec in reader.iter_decoded_messages(topics=topics, log_time_order=True)]


def test_meshes_are_the_exported_stl_in_their_frames(bags):
    d, _ = bags
    msgs = _read(d / "ef", [TOPIC_MARKERS])
    first_t, first = msgs[0][1], msgs[0][2]
    assert first_t == 0
    by_ns = {m.ns: m for m in first.markers}
    assert set(by_ns) == {NS_FEMUR, NS_INSERT}
    for ns, stl, frame in ((NS_FEMUR, "femoral_component.stl", FRAME_FEMUR), (NS_INSERT, "tibial_insert.stl", "tibia")):
        m = by_ns[ns]
        mesh = trimesh.load(str(d / "stl" / stl), process=False)  # the STL's own triangles, mm
        tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)].reshape(-1, 3) * 1e-3
        assert m.type == 11 and m.action == 0 and m.header.frame_id == frame
        assert len(m.points) == 3 * len(mesh.faces) == len(tri)  # the STL's vertex count
        pts = np.array([(p.x, p.y, p.z) for p in m.points])
        assert np.max(np.abs(pts - tri)) < 1e-8  # STL stores float32 mm
        assert m.colors == [] and m.color.a > 0
        assert m.frame_locked == (frame == FRAME_FEMUR)
    assert by_ns[NS_FEMUR].lifetime.sec == 0 == by_ns[NS_FEMUR].lifetime.nanosec  # forever


def test_tf_carries_the_pose_of_every_sample(bags):
    d, _ = bags
    run = read_run(d / "ef")
    tfs = _read(d / "ef", [TOPIC_TF])
    assert len(tfs) == len(run.t)
    p = np.array([0.01, -0.02, 0.005])  # a femoral point
    for k in (0, len(run.t) // 2, len(run.t) - 1):
        tf, world = tfs[k][2].transforms
        assert tf.header.frame_id == "tibia" and tf.child_frame_id == FRAME_FEMUR
        assert world.header.frame_id == "world" and world.child_frame_id == "tibia"
        w = world.transform.rotation  # world: +90 deg about x, superior (+y) up (+z)
        assert (w.x, w.y, w.z, w.w) == pytest.approx((math.sqrt(0.5), 0, 0, math.sqrt(0.5)), abs=1e-15)
        assert tfs[k][1] == round(run.t[k] * 1e9)
        q, tr = tf.transform.rotation, tf.transform.translation
        # Rotate p by the quaternion (v' = v + 2w (u x v) + 2 u x (u x v)) and translate.
        u = np.array([q.x, q.y, q.z])
        rot = p + 2 * q.w * np.cross(u, p) + 2 * np.cross(u, np.cross(u, p))
        got = rot + np.array([tr.x, tr.y, tr.z])
        c, s = math.cos(run.z_r[k]), math.sin(run.z_r[k])
        want = [c * p[0] - s * p[1] + run.x[k], s * p[0] + c * p[1] + run.y[k], p[2]]
        np.testing.assert_allclose(got, want, atol=1e-15)


def test_ef_insert_colours_are_the_ef_pressure(bags):
    d, cfg = bags
    run = read_run(d / "ef")
    msgs = [(t, m) for _, t, arr in _read(d / "ef", [TOPIC_MARKERS]) for m in arr.markers if m.ns == NS_PRESSURE]
    assert 50 <= len(msgs) <= 52  # 50 Hz over the 1 s cycle
    assert all(m.header.frame_id == "tibia" and m.type == 11 for _, m in msgs)
    model = ef_model_from_config(cfg)
    patch = PressurePatch(model, load_implant(cfg.geometry).insert)
    index = {round(t * 1e9): i for i, t in enumerate(run.t)}
    peaks = [model.pressures(planar(run.x[index[t]], run.y[index[t]], run.z_r[index[t]]))[0].max() for t, _ in msgs]
    k = int(np.argmax(peaks))
    t, m = msgs[k]
    p = model.pressures(planar(run.x[index[t]], run.y[index[t]], run.z_r[index[t]]))[0]
    pts, cols = patch.triangles(p, max(peaks))
    assert len(m.points) == len(m.colors) == len(pts) == 6 * np.count_nonzero(p)
    got = np.array([(c.r, c.g, c.b, c.a) for c in m.colors])
    np.testing.assert_allclose(got, cols, atol=1e-7)  # float32 colours
    # They vary with pressure: many shades, the brightest where the pressure peaks.
    assert len({tuple(c) for c in got.round(4)}) > 20
    cells = []  # each cell's pressure, in the marker's order (region by region, row-major)
    start = 0
    for reg in cfg.contact.regions.values():
        nx, nz = reg.cells
        pr = p[start:start + nx * nz].reshape(nx, nz)
        start += nx * nz
        cells.extend(pr[pr > 0])
    lum = got[::6, :3].sum(axis=1)  # inferno grows brighter with the value
    order = np.argsort(cells)
    assert np.all(np.diff(lum[order]) >= -1e-6)
    assert lum[order[-1]] > lum[order[0]] + 1.0
    # Each cell's triangles lie on the insert, just above its surface.
    xyz = np.array([(q.x, q.y, q.z) for q in m.points])
    y_ins, _ = load_implant(cfg.geometry).insert.project(xyz[:, 0], xyz[:, 2])
    assert np.all(np.abs(xyz[:, 1] - y_ins - 5e-5) < 1e-9)
    # rosbags reads every message of the bag as well (strict CDR).
    ts = typestore()
    for _topic, _, data, mtype in iter_raw(d / "ef"):
        ts.deserialize_cdr(data, mtype)


def test_surrogate_bag_has_meshes_and_tf_but_no_pressure(bags):
    d, _ = bags
    msgs = _read(d / "kriging", [TOPIC_MARKERS])
    assert len(msgs) == 1 and {m.ns for m in msgs[0][2].markers} == {NS_FEMUR, NS_INSERT}
    assert len(_read(d / "kriging", [TOPIC_TF])) == len(read_run(d / "kriging").t)


@pytest.mark.slow
def test_default_ef_bag_is_under_50_mb(default_ef_runs):
    size = sum(f.stat().st_size for f in (default_ef_runs / "ef").iterdir())
    assert size <= 50e6, f"{size / 1e6:.1f} MB"
    counts = read_run(default_ef_runs / "ef").counts
    assert counts[TOPIC_TF] == 1001 and counts[TOPIC_MARKERS] == 52


def test_scene_topics_made_apart_are_the_whole_scene():
    """/tf and /knee/markers made apart (as dynamics_node and recorder_node make them) are, in
    time order, the scene made at once, message for message; bad topics and rates are refused."""
    from knee_contact.dynamics import Trajectory
    from knee_contact.errors import ConfigError
    from knee_contact.scene import SCENE_TYPES, cdr_messages, check_marker_rate, scene_messages

    cfg = load_config(overrides={"geometry": {"implant": {"mesh_step_mm": 3.0}}})  # small meshes
    t = np.linspace(0.0, 0.1, 101)
    z = t * 0
    tr = Trajectory(t, 1e-3 * t, 0.02 - 1e-4 * t, 0.5 * t, z, z, z, z, z, z, z, z, {"backend": "test"})
    whole = cdr_messages(scene_messages(tr, cfg))
    apart = [cdr_messages(scene_messages(tr, cfg, topics=(topic,))) for topic in SCENE_TYPES]
    assert [len(a) for a in apart] == [101, 1]  # /tf per sample; the meshes (no EF: no pressure)
    merged = sorted(apart[1] + apart[0], key=lambda m: m[2])  # stable: the meshes first at t0
    assert merged == whole
    with pytest.raises(ValueError, match="/knee/marker"):
        scene_messages(tr, cfg, topics=("/knee/marker",))
    assert check_marker_rate(0.0, "--markers-hz") == 0.0
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ConfigError, match=r"parameter marker_rate_hz .*: expected a rate >= 0 Hz"):
            check_marker_rate(bad, "parameter marker_rate_hz")


def test_foxglove_layout_shows_what_the_bag_holds(bags):
    """docs/foxglove_layout.json: a 3D panel on the bag's frames and markers, and plots whose
    message paths resolve to numbers in the bag's messages."""
    import json
    import re

    d, _ = bags
    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove_layout.json").read_text())
    panels = layout["configById"]
    three_d = [c for k, c in panels.items() if k.startswith("3D!")]
    assert len(three_d) == 1 and three_d[0]["followTf"] == "world"
    assert three_d[0]["topics"][TOPIC_MARKERS]["visible"] is True

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, none missing
    paths = [p["value"] for k, c in panels.items() if k.startswith("Plot!") for p in c["paths"]]
    assert len(paths) >= 6
    topics = sorted({p.split(".", 1)[0] for p in paths})
    first = {}
    for topic, _, msg in _read(d / "ef", topics):
        first.setdefault(topic, msg)
    for p in paths:
        topic, rest = p.split(".", 1)
        v = first[topic]
        for part in rest.split("."):
            m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", part)
            v = getattr(v, m.group(1))
            if m.group(2) is not None:
                v = v[int(m.group(2))]
        assert isinstance(v, float), p


def test_rviz_config_shows_what_the_nodes_publish():
    """docs/knee_contact.rviz: its fixed frame and TF frames are the frames of the live /tf,
    its MarkerArray display is on the live /knee/markers with the scene's namespaces, and its
    queue holds a whole default cycle's markers (they come in one burst, the meshes first)."""
    from knee_contact.bag import FRAME
    from knee_contact.scene import FRAME_WORLD, MARKER_RATE_HZ, transforms

    rviz = yaml.safe_load((Path(__file__).resolve().parents[1] / "docs" / "knee_contact.rviz").read_text())
    vm = rviz["Visualization Manager"]
    # The frames of what dynamics_node publishes on /tf (knee_contact.ros.convert.tf_message).
    frames = {f for parent, child, _, _ in transforms(1e-3, 0.02, 0.3, 1e-4, 0.01, 0.02) for f in (parent, child)}
    assert {FRAME, FRAME_FEMUR, FRAME_WORLD} <= frames  # the markers' frames among them
    assert vm["Global Options"]["Fixed Frame"] == FRAME_WORLD
    displays = {d["Class"]: d for d in vm["Displays"]}
    tf = displays["rviz_default_plugins/TF"]
    assert tf["Enabled"] is True and set(tf["Frames"]) - {"All Enabled"} == frames
    markers = displays["rviz_default_plugins/MarkerArray"]
    assert markers["Enabled"] is True and markers["Topic"]["Value"] == TOPIC_MARKERS
    assert set(markers["Namespaces"]) == {NS_FEMUR, NS_INSERT, NS_PRESSURE}
    topic = markers["Topic"]
    # The publisher is reliable and volatile: a reliable or best-effort, volatile reader matches it.
    assert topic["Durability Policy"] == "Volatile" and topic["Reliability Policy"] in ("Reliable", "Best Effort")
    cycle = load_config().dynamics.cycle_s
    per_cycle = 1 + len(np.arange(0.0, cycle + 1e-9, 1.0 / MARKER_RATE_HZ))  # the meshes and the patches
    assert topic["History Policy"] == "Keep All" or topic["Depth"] >= per_cycle

