"""BVH input to `mpx synth-imu`: one BVH per supported rig written here, hand-computed cases, bad files.

The writer below turns a procedural motion into a BVH in a rig's joint names, axes, units, rest pose
and frame rate (Euler angles from scipy, not from the reader's code). Because a writer that is the
reader's inverse could agree with a wrong reader, hand-computed cases pin the conventions: one known
elbow rotation, a hand-written root motion in inches with z up, and an A-pose rest.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from mobileposer_export.cli import main
from mobileposer_export.motion.bvh import RIGS as BVH_RIGS
from mobileposer_export.synth.motion import generate
from reference_runtime.constants import JOINT_NAMES, SMPL_PARENTS
from reference_runtime.body.rotations import forward_kinematics, local_to_global
from reference_runtime.body.skeleton import default_skeleton

DEMO = Path(__file__).resolve().parent.parent / "golden" / "checkpoints" / "demo.pt"
SKEL = default_skeleton()
REST = SKEL.rest_joints.astype(np.float64)

# SMPL joint name -> BVH joint name: the reader's tables (one copy of each rig's names); Mixamo files
# carry the `mixamorig:` namespace prefix, which the reader drops.
CMU, MVN, MVN_CHEST, ROKOKO = (BVH_RIGS[r]["map"] for r in ("cmu", "mvn", "mvn-chest", "rokoko"))
MIXAMO = {k: "mixamorig:" + v for k, v in BVH_RIGS["mixamo"]["map"].items()}

Y_UP = np.eye(3)
# z up, +x to the character's right, facing +y: rows are the SMPL axes (left, up, forward) in file axes
Z_UP = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
CMU_UNIT = 0.0254 / 0.45


def _rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


A_POSE = {"l_shoulder": _rz(-45), "l_elbow": _rz(-45), "l_wrist": _rz(-45), "l_hand": _rz(-45),
          "r_shoulder": _rz(45), "r_elbow": _rz(45), "r_wrist": _rz(45), "r_hand": _rz(45)}

RIGS = {
    # rig: names, unmapped joints inserted halfway along an SMPL bone (name, SMPL child), unmapped leaves
    # (name, SMPL parent), axes, unit (m per file unit), unit name, fps, rotation order, 6 channels everywhere
    "cmu": dict(names=CMU, between=[("LHipJoint", "l_hip"), ("RHipJoint", "r_hip"), ("Neck1", "head")],
                leaves=[("LThumb", "l_wrist"), ("RThumb", "r_wrist")], axes=Y_UP, unit=CMU_UNIT, units="cmu",
                up="y", fps=120, order="ZYX", all6=False, rest={}),
    "mixamo": dict(names=MIXAMO, between=[], leaves=[("mixamorig:HeadTop_End", "head")], axes=Y_UP, unit=0.01,
                   units="cm", up="y", fps=30, order="ZXY", all6=True, rest=A_POSE),
    "mvn": dict(names=MVN, between=[("T12", "spine3")], leaves=[], axes=Z_UP, unit=0.01, units="cm", up="z",
                fps=60, order="ZXY", all6=False, rest={}),
    "mvn-chest": dict(names=MVN_CHEST, between=[("Chest3", "spine3")], leaves=[], axes=Y_UP, unit=0.01,
                      units="cm", up="y", fps=60, order="YXZ", all6=False, rest={}),
    "rokoko": dict(names=ROKOKO, between=[("Spine3", "spine3")], leaves=[], axes=Y_UP, unit=1.0, units="m",
                   up="y", fps=100, order="YXZ", all6=False, rest={}),
}


def _nodes(spec):
    """[(bvh name, parent node index, SMPL joint or None, rest position in SMPL axes and metres)], parents first."""
    names, rest_rot = spec["names"], spec["rest"]
    smpl_index = {n: i for i, n in enumerate(JOINT_NAMES)}
    align = [rest_rot.get(n, np.eye(3)) for n in JOINT_NAMES]
    between = {smpl_index[child]: name for name, child in spec["between"]}
    nodes, node_of = [], {}
    for k, smpl_name in enumerate(JOINT_NAMES):
        if smpl_name not in names:
            continue
        if k == 0:
            node_of[0] = len(nodes)
            nodes.append((names[smpl_name], -1, 0, REST[0].copy()))
            continue
        a = SMPL_PARENTS[k]
        parent = node_of[a]
        bone = align[a] @ (REST[k] - REST[a])
        if k in between:
            nodes.append((between[k], parent, None, nodes[parent][3] + 0.5 * bone))
            parent = len(nodes) - 1
        node_of[k] = len(nodes)
        nodes.append((names[smpl_name], parent, k, nodes[node_of[a]][3] + bone))
    for name, smpl_parent in spec["leaves"]:
        p = node_of[smpl_index[smpl_parent]]
        nodes.append((name, p, None, nodes[p][3] + np.array([0.0, 0.07, 0.02])))
    return nodes, align


def write_bvh(path, spec, pose, tran, fps=None):
    """Write local rotations (T, 24, 3, 3) and pelvis positions (T, 3) at 30 fps as the rig's BVH."""
    fps = fps or spec["fps"]
    nodes, align = _nodes(spec)
    a, unit, order = spec["axes"], spec["unit"], spec["order"]
    # resample the 30 fps source to the file's rate: slerp per joint, linear translation
    t_src = np.arange(pose.shape[0]) / 30.0
    t_out = np.arange(int(np.floor(t_src[-1] * fps + 1e-9)) + 1) / fps
    local = np.stack([Slerp(t_src, Rotation.from_matrix(pose[:, j]))(t_out).as_matrix() for j in range(24)], 1)
    tran = np.stack([np.interp(t_out, t_src, tran[:, c]) for c in range(3)], 1)
    glob_smpl = local_to_global(local, SMPL_PARENTS)
    n = len(nodes)
    glob = np.empty((len(t_out), n, 3, 3))
    # unmapped joints move (up to 10 degrees) and the mapped joints below them undo it in their local
    # rotation, as a real rig's extra joints share a bend: the reader must fold them in, not drop them
    wobble = Rotation.from_rotvec(np.stack([0.17 * np.sin(2 * np.pi * t_out), 0.1 * np.cos(3 * t_out),
                                            np.zeros_like(t_out)], 1)).as_matrix()
    for i, (_, parent, k, _) in enumerate(nodes):
        glob[:, i] = glob_smpl[:, k] @ align[k].T if k is not None else glob[:, parent] @ wobble
    rows = []
    chans = {}
    lines = ["HIERARCHY"]
    rot_names = " ".join(f"{c}rotation" for c in order)

    def block(i, depth):
        name, parent, _, pos = nodes[i]
        pad = "  " * depth
        offset = a.T @ (pos - (nodes[parent][3] if parent >= 0 else 0.0)) / unit
        lines.append(f"{pad}{'ROOT' if parent < 0 else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}")
        six = parent < 0 or spec["all6"]
        positions = "Xposition Yposition Zposition " if six else ""
        lines.append(f"{pad}  CHANNELS {6 if six else 3} {positions}{rot_names}")
        chans[i] = (six, offset)
        kids = [c for c in range(n) if nodes[c][1] == i]
        for c in kids:
            block(c, depth + 1)
        if not kids:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0.000000 {0.05 / unit:.6f} 0.000000",
                          pad + "  }"])
        lines.append(pad + "}")
    block(0, 0)
    order_written = []
    stack = [0]
    while stack:  # the order blocks were written in: depth first, children in index order
        i = stack.pop()
        order_written.append(i)
        stack.extend(reversed([c for c in range(n) if nodes[c][1] == i]))
    for t in range(len(t_out)):
        row = []
        for i in order_written:
            parent = nodes[i][1]
            rel = glob[t, i] if parent < 0 else glob[t, parent].T @ glob[t, i]
            euler = Rotation.from_matrix(a.T @ rel @ a).as_euler(order, degrees=True)
            six, offset = chans[i]
            if six:
                row.extend(a.T @ tran[t] / unit if parent < 0 else offset)
            row.extend(euler)
        rows.append(" ".join(f"{v:.6f}" for v in row))
    lines += ["MOTION", f"Frames: {len(rows)}", f"Frame Time: {1.0 / fps:.8f}"] + rows
    Path(path).write_text("\n".join(lines) + "\n")
    return len(t_out)


def _synth(bvh, out, *extra):
    with pytest.raises(SystemExit) as exc:
        main(["synth-imu", str(bvh), "--out", str(out), "--json", *map(str, extra)])
    return exc.value.code


def _angles(r1, r2):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(
        np.swapaxes(r1, -1, -2).reshape(-1, 3, 3) @ r2.reshape(-1, 3, 3)).as_rotvec(), axis=-1)).reshape(r1.shape[:-2])


@pytest.fixture(scope="module")
def walk():
    m = generate("walk", 2.0, seed=4, skeleton=SKEL)
    return m.pose, m.tran


# Exact rates and T-pose rests come back to the written precision. rokoko: 100 fps resampled to 30 fps by
# interpolation (the source turns up to 19 deg per frame). mixamo's A-pose rest turns the arms 45 deg about
# the forward axis; bone directions do not show twist about a bone, and the reader's smallest rotation
# differs from that turn by a twist about the upper arm (measured 3.9 deg, carried down the arm) while
# every joint position stays exact.
ROT_TOL_DEG = {"cmu": 1e-3, "mixamo": 1e-3, "mvn": 1e-3, "mvn-chest": 1e-3, "rokoko": 1.5}
ARM_TWIST_TOL_DEG = 4.5
TRAN_TOL_M = {"cmu": 1e-5, "mixamo": 1e-5, "mvn": 1e-5, "mvn-chest": 1e-5, "rokoko": 2e-3}
JOINT_TOL_M = {"cmu": 1e-5, "mixamo": 1e-5, "mvn": 1e-5, "mvn-chest": 1e-5, "rokoko": 5e-3}


@pytest.mark.parametrize("rig", list(RIGS))
def test_bvh_of_each_rig_recovers_the_motion_and_replays(tmp_path, capsys, monkeypatch, walk, rig):
    spec = RIGS[rig]
    # frames are converted in blocks; small blocks put block boundaries all through this short file
    monkeypatch.setattr("mobileposer_export.motion.bvh.CHUNK_FRAMES", 7)
    pose, tran = walk
    bvh, out, replayed = tmp_path / f"{rig}.bvh", tmp_path / f"{rig}_imu.npz", tmp_path / f"{rig}_out.npz"
    write_bvh(bvh, spec, pose, tran)
    capsys.readouterr()
    assert _synth(bvh, out) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["bvh"]["rig"] == rig and summary["bvh"]["units"] == spec["units"]
    assert summary["bvh"]["up"] == spec["up"] and summary["source_fps"] == pytest.approx(spec["fps"], rel=1e-6)
    unmapped = [n for n, _ in spec["between"]] + [n for n, _ in spec["leaves"]]
    assert sorted(summary["bvh"]["unmapped_bvh"]) == sorted(unmapped)
    assert summary["bvh"]["unmapped_smpl"] == [n for n in JOINT_NAMES if n not in spec["names"]]
    assert "not mapped" in captured.err and (not unmapped or unmapped[0] in captured.err)
    with np.load(out) as data:
        got_pose, got_tran, imu = data["pose"], data["tran"], data["imu"]
    frames = got_pose.shape[0]
    assert frames >= pose.shape[0] - 1 and imu.shape == (frames, 60) and np.isfinite(imu).all()
    for names, tol in (([n for n in spec["names"] if n not in spec["rest"]], ROT_TOL_DEG[rig]),
                       ([n for n in spec["names"] if n in spec["rest"]], ARM_TWIST_TOL_DEG)):
        k = [JOINT_NAMES.index(n) for n in names]
        err = _angles(got_pose[:, k].astype(np.float64), pose[:frames, k])
        assert not k or err.max() < tol, f"{rig}: max angle error {err.max():.4f} deg"
    assert np.abs(got_tran - tran[:frames]).max() < TRAN_TOL_M[rig]
    _, got_joints = forward_kinematics(got_pose.astype(np.float64), REST, root_position=got_tran)
    _, want_joints = forward_kinematics(pose[:frames], REST, root_position=tran[:frames])
    assert np.linalg.norm(got_joints - want_joints, axis=-1).max() < JOINT_TOL_M[rig]
    with pytest.raises(SystemExit) as exc:
        main(["replay", str(out), "--checkpoint", str(DEMO), "--out", str(replayed)])
    assert exc.value.code == 0
    with np.load(replayed) as data:
        assert data["pose"].shape[0] == frames and np.isfinite(data["pose"]).all()


def _hand_file(tmp_path, spec, values, frames=3):
    """The rig's rest hierarchy; every frame holds the given channel values {(joint, channel): number}, else
    zero (position channels of non-root joints keep their OFFSET)."""
    path = tmp_path / "hand.bvh"
    write_bvh(path, spec, np.tile(np.eye(3), (2, 24, 1, 1)), np.zeros((2, 3)), fps=30)
    head = path.read_text().split("MOTION")[0]
    row, joint = [], None
    for line in head.splitlines():
        words = line.split()
        if words[0] in ("ROOT", "JOINT"):
            joint = words[1]
        elif words[0] == "OFFSET":
            offset = [float(v) for v in words[1:]]
        elif words[0] == "CHANNELS":
            for c in words[2:]:
                keep = c.endswith("position") and joint != spec["names"]["pelvis"]
                row.append(values.get((joint, c), offset["XYZ".index(c[0])] if keep else 0.0))
    text = " ".join(f"{v:g}" for v in row)
    path.write_text(head + f"MOTION\nFrames: {frames}\nFrame Time: 0.0333333\n" + (text + "\n") * frames)
    return path


def test_hand_computed_elbow_rotation_and_root_translation_in_cm_y_up(tmp_path):
    spec = dict(RIGS["cmu"], unit=0.01, units="cm")
    path = _hand_file(tmp_path, spec, {("Hips", "Xposition"): 10.0, ("Hips", "Yposition"): 95.0,
                                       ("Hips", "Zposition"): 20.0, ("LeftForeArm", "Zrotation"): 90.0,
                                       ("LeftLeg", "Zrotation"): 90.0, ("LeftLeg", "Xrotation"): 90.0})
    out = tmp_path / "o.npz"
    assert _synth(path, out) == 0
    with np.load(out) as data:
        pose, tran = data["pose"].astype(np.float64), data["tran"]
    # 90 degrees about +z (forward) in a y-up file: x -> y, the forearm turns from pointing left to up
    np.testing.assert_allclose(pose[:, 18], np.tile([[0, -1, 0], [1, 0, 0], [0, 0, 1]], (3, 1, 1)), atol=1e-6)
    # channels listed Z, Y, X apply as Rz(90) Ry(0) Rx(90): x -> y, y -> z, z -> x
    np.testing.assert_allclose(pose[:, 4], np.tile([[0, 0, 1], [1, 0, 0], [0, 1, 0]], (3, 1, 1)), atol=1e-6)
    others = [k for k in range(24) if k not in (4, 18)]
    np.testing.assert_allclose(pose[:, others], np.tile(np.eye(3), (3, 22, 1, 1)), atol=1e-6)
    np.testing.assert_allclose(tran, np.tile([0.10, 0.95, 0.20], (3, 1)), atol=1e-6)


def test_hand_computed_root_motion_in_inches_z_up(tmp_path):
    spec = dict(RIGS["mvn"], unit=0.0254, units="inch")
    path = _hand_file(tmp_path, spec, {("Pelvis", "Xposition"): 10.0, ("Pelvis", "Yposition"): 20.0,
                                       ("Pelvis", "Zposition"): 37.0, ("Pelvis", "Zrotation"): 90.0,
                                       ("LeftForeArm", "Zrotation"): 90.0})
    out = tmp_path / "o.npz"
    assert _synth(path, out) == 0
    with np.load(out) as data:
        pose, tran = data["pose"].astype(np.float64), data["tran"]
    # file x is the body's right, y forward, z up: SMPL (left, up, forward) = (-x, z, y), inches -> m
    np.testing.assert_allclose(tran, np.tile([-0.254, 0.9398, 0.508], (3, 1)), atol=1e-6)
    # 90 degrees about the file's z (up) is 90 degrees about SMPL's y: z -> x
    ry90 = np.tile([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], (3, 1, 1))
    np.testing.assert_allclose(pose[:, 0], ry90, atol=1e-6)
    np.testing.assert_allclose(pose[:, 18], ry90, atol=1e-6)


def test_a_pose_rest_is_aligned_to_smpl_bones(tmp_path):
    spec = RIGS["mixamo"]
    path = _hand_file(tmp_path, spec, {("mixamorig:Hips", "Yposition"): 95.0})
    out = tmp_path / "o.npz"
    assert _synth(path, out) == 0
    with np.load(out) as data:
        pose = data["pose"][0].astype(np.float64)
    _, joints = forward_kinematics(pose, REST)
    nodes, _ = _nodes(spec)
    file_pos = {name: p for name, _, _, p in nodes}
    for a, b in (("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"), ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist")):
        got = joints[JOINT_NAMES.index(b)] - joints[JOINT_NAMES.index(a)]
        want = file_pos[MIXAMO[b]] - file_pos[MIXAMO[a]]
        cos = got @ want / np.linalg.norm(got) / np.linalg.norm(want)
        assert np.degrees(np.arccos(min(cos, 1.0))) < 0.01
        # each arm bone hangs 45 degrees lower than in the default T-pose rest, as written
        rest = REST[JOINT_NAMES.index(b)] - REST[JOINT_NAMES.index(a)]
        drop = np.degrees(np.arcsin(-got[1] / np.linalg.norm(got)) - np.arcsin(-rest[1] / np.linalg.norm(rest)))
        assert drop == pytest.approx(45, abs=0.5)


def test_mixamo_names_without_the_colon_are_mixamo(tmp_path, capsys):
    # three.js and some exporters run the prefix into the name: mixamorigHips
    names = {k: v.replace("mixamorig:", "mixamorig") for k, v in MIXAMO.items()}
    spec = dict(RIGS["mixamo"], names=names, leaves=[], rest={})
    path = _hand_file(tmp_path, spec, {})
    capsys.readouterr()
    assert _synth(path, tmp_path / "o.npz") == 0
    assert json.loads(capsys.readouterr().out)["bvh"]["rig"] == "mixamo"


def test_map_file_for_an_unknown_rig(tmp_path, walk):
    names = {k: f"bone_{i:02d}" for i, k in enumerate(CMU)}
    spec = dict(RIGS["cmu"], names=names, between=[], leaves=[])
    path, out, mapping = tmp_path / "custom.bvh", tmp_path / "o.npz", tmp_path / "map.json"
    write_bvh(path, spec, *walk)
    assert _synth(path, out) == 2  # no known rig
    mapping.write_text(json.dumps({v: k for k, v in names.items()}))
    assert _synth(path, out, "--map", mapping) == 0
    with np.load(out) as data:
        err = _angles(data["pose"].astype(np.float64), walk[0][:data["pose"].shape[0]])
    assert err.max() < 1e-3


VALID = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {
      OFFSET 0 10 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 90 0 0 0 0 0 0 0
0 90 0 0 0 0 0 0 0
"""


def _refused(capsys, path, text):
    """synth-imu on a BVH holding `text`: exits 2 and writes nothing; returns what it said."""
    out = path.with_suffix(".npz")
    path.write_text(text)
    capsys.readouterr()
    assert _synth(path, out) == 2
    assert not out.exists()
    return capsys.readouterr().err


def test_frame_rows_beyond_the_frames_count_exit_2_naming_the_first_extra_row(tmp_path, capsys):
    err = _refused(capsys, tmp_path / "long.bvh", VALID + "0 90 0 0 0 0 0 0 0\n")
    assert "line 21:" in err and "Frames: 2" in err, err


@pytest.mark.parametrize("case, line, text", [
    ("no HIERARCHY", 1, "HIERARCHX"),
    ("channel count", 9, "    CHANNELS 3 Zrotation Yrotation"),
    ("unknown channel", 9, "    CHANNELS 3 Zrotation Yrotation Wrotation"),
    ("bad offset", 8, "    OFFSET 0 10"),
    ("no MOTION", 16, "MOTIONS"),
    ("frames count", 17, "Frames: 3"),
    ("short row", 20, "0 90 0 0 0 0 0 0"),
    ("non-numeric", 20, "0 90 0 0 0 0 0 abc 0"),
    ("unknown rig", 2, "ROOT Hips"),
])
def test_malformed_bvh_exits_2_naming_the_line(tmp_path, capsys, case, line, text):
    lines = VALID.splitlines()
    lines[line - 1] = text
    err = _refused(capsys, tmp_path / "bad.bvh", "\n".join(lines) + "\n")
    assert f"line {line}:" in err and "bad.bvh" in err and "Traceback" not in err, err
