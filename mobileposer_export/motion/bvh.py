"""BVH motion capture files -> the 24-joint SMPL motion synth-imu takes (local rotations, root global, y up).

Parser: our own. bvhio (PyPI) would add pyglm and spatial-transform to every install, and its errors
do not name the file line (a non-numeric value on line 20 of a small file is reported at "line 7").
BVH is a small grammar; here every error names the line: missing HIERARCHY / MOTION, OFFSET without
three numbers, a CHANNELS count that disagrees with the names listed, unknown channels, a frame row
with the wrong number of values or a non-numeric one, a Frames count that disagrees with the rows.

Rig: joint names (namespace prefixes such as `mixamorig:` dropped, case ignored) are matched against
the tables in RIGS; the rig that matches most names and has every joint in REQUIRED wins. `--map`
gives the mapping instead (BVH joint name -> SMPL joint name). Each SMPL joint gets the rotation of
its BVH joint *in the world*, so BVH joints that are not mapped (CMU's LHipJoint and Neck1, MVN's T12,
...) are folded into the mapped joints below them; SMPL joints with no BVH counterpart get identity
local rotation (e.g. the hands of MVN, which has no finger joints).

Rest pose: a BVH's rest pose (all channels zero) need not be SMPL's T-pose (A-pose arms, bones along
other directions). For each mapped SMPL joint j, C_j is the rotation that takes the SMPL rest bone
directions out of j (to its nearest mapped descendants) onto the BVH rest directions between the
same joints: for one bone, the parent's C followed by the smallest rotation still needed (so a
limb keeps one frame down its chain); for several (pelvis, spine3), the least-squares rotation
(Kabsch, unit vectors); for none, the parent's C. Then SMPL global rotation G_j = B_j C_j, with B_j
the BVH joint's global rotation: at BVH rest every SMPL bone lies along its BVH bone, and in every
frame it turns with it (bone lengths stay the skeleton's). Twist about a single bone is not
observable from bone directions: an A-pose rest (arms turned 45 degrees about the forward axis)
comes out with a constant twist of about 4 degrees about the upper arm, because the default rest
arm is not quite horizontal and the smallest rotation is not that turn. SMPL local = G_parent^T G_j.

Axes: up is the rest-pose direction pelvis -> head snapped to the nearest axis (or `--up`), left the
right -> left hip and shoulder direction; the world is turned to y up, +x left, facing +z. Units:
from the rest thigh + shank length (about 0.8 m for an adult), the unit in UNITS that gives the
closest length (or `--units`); `cmu` is the CMU database's BVH unit (1/0.45 inch). Rate: Frame Time;
resampled to 30 fps as AMASS motions are. Translation: the world position of the BVH joint mapped to
the pelvis (root position channels replace the OFFSET). Bone lengths are not retargeted: the motion
drives the chosen skeleton's bones, with the BVH's translation in metres.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reference_runtime.constants import FPS, JOINT_NAMES, N_JOINTS, SMPL_PARENTS
from reference_runtime.errors import InputError
from reference_runtime.io.files import read_bytes, read_json
from reference_runtime.body.rotations import matrix_to_axis_angle
from reference_runtime.body.skeleton import Skeleton

from mobileposer_export.motion.amass import MotionData, resample

CHANNELS = ("xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation")
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.0254 / 0.45}
UPS = ("x", "y", "z")
CHUNK_FRAMES = 4096  # frames converted at a time: a long capture needs no (T, joints, 3, 3) arrays at once
ADULT_LEG_M = 0.8  # thigh + shank of an adult, for telling units apart
LEG_RANGE_M = (0.35, 1.4)

def _rig(signature: tuple[str, ...], center: dict[str, str], **sided: str) -> dict:
    """A rig table; each `sided` SMPL joint (hip, knee, ...) is named "Left..." / "Right..." in every rig."""
    names = dict(center)
    for smpl, bvh in sided.items():
        names.update({f"l_{smpl}": "Left" + bvh, f"r_{smpl}": "Right" + bvh})
    return {"map": names, "signature": signature}


_LIMBS = dict(collar="Shoulder", elbow="ForeArm", wrist="Hand")  # the arm names most rigs share
# SMPL joint name -> BVH joint name, per rig; `signature` names are unmapped joints typical of the rig.
RIGS: dict[str, dict] = {
    "cmu": _rig(("LHipJoint", "RHipJoint", "Neck1", "LThumb", "RThumb"),
                dict(pelvis="Hips", spine1="LowerBack", spine2="Spine", spine3="Spine1", neck="Neck", head="Head"),
                hip="UpLeg", knee="Leg", ankle="Foot", foot="ToeBase", shoulder="Arm", hand="FingerBase", **_LIMBS),
    "mixamo": _rig(("HeadTop_End", "LeftToe_End", "RightToe_End"),
                   dict(pelvis="Hips", spine1="Spine", spine2="Spine1", spine3="Spine2", neck="Neck", head="Head"),
                   hip="UpLeg", knee="Leg", ankle="Foot", foot="ToeBase", shoulder="Arm", hand="HandMiddle1",
                   **_LIMBS),
    "mvn": _rig(("T12",), dict(pelvis="Pelvis", spine1="L5", spine2="L3", spine3="T8", neck="Neck", head="Head"),
                hip="UpperLeg", knee="LowerLeg", ankle="Foot", foot="Toe", shoulder="UpperArm", **_LIMBS),
    # MVN's BVH export as found in files in the wild: Chest..Chest4, Collar/Shoulder/Elbow/Wrist, Hip/Knee/Ankle
    "mvn-chest": _rig(("Chest3",),
                      dict(pelvis="Hips", spine1="Chest", spine2="Chest2", spine3="Chest4", neck="Neck", head="Head"),
                      hip="Hip", knee="Knee", ankle="Ankle", foot="Toe", collar="Collar", shoulder="Shoulder",
                      elbow="Elbow", wrist="Wrist"),
    # Rokoko's Newton skeleton; names checked against third-party code, not against a Rokoko Studio export.
    "rokoko": _rig(("Spine3", "LeftToeTip", "RightToeTip"),
                   dict(pelvis="Hips", spine1="Spine1", spine2="Spine2", spine3="Spine4", neck="Neck", head="Head"),
                   hip="Thigh", knee="Shin", ankle="Foot", foot="Toe", shoulder="Arm", **_LIMBS),
}
# The sensor bones (thighs, forearms, head) and what orients them.
REQUIRED = ("pelvis", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_shoulder", "r_shoulder",
            "l_elbow", "r_elbow", "l_wrist", "r_wrist", "head")


@dataclass
class BvhJoint:
    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...]   # lower-case channel names
    first: int                  # index of its first channel in a frame row
    line: int


@dataclass
class Bvh:
    path: Path
    joints: list[BvhJoint]
    motion: np.ndarray          # (T, channels)
    frame_time: float


# ---- parsing ---------------------------------------------------------------------------------------


class _Tokens:
    """The hierarchy's tokens, each with its line number; braces are tokens of their own."""

    def __init__(self, path, lines: list[tuple[int, str]]):
        self.path = path
        self.items = [(tok, n) for n, text in lines for tok in re.findall(r"[{}]|[^\s{}]+", text)]
        self.pos = 0
        self.last_line = lines[-1][0] if lines else 1

    def error(self, line: int, problem: str) -> InputError:
        return InputError(self.path, None, f"line {line}: {problem}")

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.error(self.last_line, f"hierarchy ends early; expected {what}")
        self.pos += 1
        return self.items[self.pos - 1]

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok.lower() != word.lower():
            raise self.error(line, f"expected {word!r}, got {tok!r}")
        return line

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.pos < len(self.items) and self.items[self.pos][1] == line:
            tok = self.items[self.pos][0]
            if tok in ("{", "}"):
                break
            out.append(tok)
            self.pos += 1
        return out

    def numbers(self, line: int, keyword: str, count: int) -> np.ndarray:
        values = self.rest_of_line(line)
        if len(values) != count:
            raise self.error(line, f"{keyword} expects {count} numbers, got {len(values)}")
        return np.array([_number(self, v, line, keyword) for v in values])


def _number(tokens: _Tokens, text: str, line: int, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise tokens.error(line, f"{what}: {text!r} is not a number") from None
    if not np.isfinite(value):
        raise tokens.error(line, f"{what}: {text!r} is not a finite number")
    return value


def _parse_joint(tok: _Tokens, bvh: Bvh, parent: int, n_channels: int) -> int:
    """One ROOT/JOINT block, its keyword already read; returns the channel count so far."""
    name, line = tok.next("a joint name")
    if name in ("{", "}"):
        raise tok.error(line, "expected a joint name")
    if any(j.name == name for j in bvh.joints):
        raise tok.error(line, f"joint name {name!r} is used twice")
    tok.expect("{")
    index = len(bvh.joints)
    joint = BvhJoint(name, parent, None, (), 0, line)
    bvh.joints.append(joint)
    while True:
        word, wline = tok.next(f"OFFSET, CHANNELS, JOINT, End Site or '}}' in joint {name!r}")
        key = word.upper()
        if key == "OFFSET":
            joint.offset = tok.numbers(wline, "OFFSET", 3)
        elif key == "CHANNELS":
            values = tok.rest_of_line(wline)
            if not values or not values[0].isdigit():
                raise tok.error(wline, f"CHANNELS expects a count, then that many channel names, got {values[:1]}")
            count, names = int(values[0]), [v.lower() for v in values[1:]]
            if count != len(names):
                raise tok.error(wline, f"CHANNELS says {count} channels but lists {len(names)}")
            for v in names:
                if v not in CHANNELS:
                    raise tok.error(wline, f"unknown channel {v!r}; expected Xposition, Yposition, Zposition, "
                                           f"Xrotation, Yrotation or Zrotation")
            if len(set(names)) != len(names):
                raise tok.error(wline, "a channel is listed twice")
            joint.channels, joint.first = tuple(names), n_channels
            n_channels += count
        elif key == "JOINT":
            n_channels = _parse_joint(tok, bvh, index, n_channels)
        elif key == "END":
            tok.expect("Site")
            tok.expect("{")
            oline = tok.expect("OFFSET")
            tok.numbers(oline, "OFFSET", 3)  # checked; an end site drives nothing here
            tok.expect("}")
        elif key == "}":
            break
        else:
            raise tok.error(wline, f"unexpected {word!r} in joint {name!r}")
    if joint.offset is None:
        raise tok.error(line, f"joint {name!r} has no OFFSET")
    return n_channels


def read_bvh(path) -> Bvh:
    path = Path(path)
    text = read_bytes(path, "BVH file").decode("utf-8", errors="replace")
    lines = [(n, t) for n, t in enumerate(text.splitlines(), 1) if t.strip()]
    if not lines or lines[0][1].split()[0].upper() != "HIERARCHY":
        got = repr(lines[0][1].split()[0]) if lines else "an empty file"
        raise InputError(path, None, f"line {lines[0][0] if lines else 1}: expected HIERARCHY, got {got}")
    motion_at = next((k for k, (_, t) in enumerate(lines) if t.split()[0].upper() == "MOTION"), len(lines))
    tok = _Tokens(path, lines[1:motion_at])
    bvh = Bvh(path, [], np.zeros((0, 0)), 0.0)
    tok.expect("ROOT")
    n_channels = _parse_joint(tok, bvh, -1, 0)
    if tok.pos < len(tok.items):
        extra, eline = tok.items[tok.pos]
        raise tok.error(eline, f"expected MOTION after the hierarchy, got {extra!r}")
    if motion_at == len(lines):
        raise tok.error(lines[-1][0], "no MOTION section after the hierarchy")
    rest = lines[motion_at + 1:]
    header = [("Frames", r"frames\s*:\s*(\S+)"), ("Frame Time", r"frame\s+time\s*:\s*(\S+)")]
    values = []
    for k, (label, pattern) in enumerate(header):
        if k >= len(rest):
            raise tok.error(lines[-1][0], f"expected a '{label}:' line after MOTION")
        n, line_text = rest[k]
        m = re.fullmatch(pattern, line_text.strip(), re.IGNORECASE)
        if not m:
            raise tok.error(n, f"expected '{label}: <number>', got {line_text.strip()!r}")
        values.append(_number(tok, m.group(1), n, label))
    frames, frame_time = values
    frames_line = rest[0][0]
    if frames != int(frames) or frames < 2:
        raise tok.error(frames_line, f"Frames: expected a whole number of at least 2, got {rest[0][1].split()[-1]}")
    if not frame_time > 0:
        raise tok.error(rest[1][0], f"Frame Time: expected seconds per frame > 0, got {frame_time:g}")
    rows = rest[2:]
    if len(rows) > frames:
        raise tok.error(rows[int(frames)][0], f"frame row {int(frames) + 1}, beyond Frames: {int(frames)} "
                                              f"(line {frames_line})")
    if len(rows) < frames:
        raise tok.error(frames_line, f"Frames: says {int(frames)} but {len(rows)} frame rows follow")
    data = np.empty((len(rows), n_channels))
    for r, (n, line_text) in enumerate(rows):
        parts = line_text.split()
        if len(parts) != n_channels:
            raise tok.error(n, f"frame row has {len(parts)} values; the hierarchy has {n_channels} channels")
        try:
            data[r] = [float(v) for v in parts]
        except ValueError:
            bad = next(v for v in parts if not _is_float(v))
            raise tok.error(n, f"frame value {bad!r} is not a number") from None
        if not np.all(np.isfinite(data[r])):
            raise tok.error(n, "frame row holds a non-finite value")
    bvh.motion, bvh.frame_time = data, frame_time
    return bvh


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


# ---- kinematics of the BVH rig -----------------------------------------------------------------------


def _axis_rotation(axis: str, degrees: np.ndarray) -> np.ndarray:
    a = np.radians(degrees)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    rows = {"x": (o, z, z, z, c, -s, z, s, c), "y": (c, z, s, z, o, z, -s, z, c), "z": (c, -s, z, s, c, z, z, z, o)}
    return np.stack(rows[axis], axis=-1).reshape(a.shape + (3, 3))


def bvh_forward(bvh: Bvh, rows: slice = slice(None)):
    """Global rotations (T, J, 3, 3) and positions (T, J, 3) of some frames, in the file's axes and units.

    Rotation channels apply in the order listed (R = R_first R_second R_third); position channels
    replace that component of the OFFSET.
    """
    motion = bvh.motion[rows]
    t = motion.shape[0]
    n = len(bvh.joints)
    glob = np.empty((t, n, 3, 3))
    pos = np.empty((t, n, 3))
    for i, joint in enumerate(bvh.joints):
        local = np.broadcast_to(np.eye(3), (t, 3, 3))
        offset = np.broadcast_to(joint.offset, (t, 3)).copy()
        for k, ch in enumerate(joint.channels):
            values = motion[:, joint.first + k]
            if ch.endswith("rotation"):
                local = local @ _axis_rotation(ch[0], values)
            else:
                offset[:, "xyz".index(ch[0])] = values
        if joint.parent < 0:
            glob[:, i], pos[:, i] = local, offset
        else:
            glob[:, i] = glob[:, joint.parent] @ local
            pos[:, i] = pos[:, joint.parent] + np.einsum("tab,tb->ta", glob[:, joint.parent], offset)
    return glob, pos


def rest_positions(bvh: Bvh) -> np.ndarray:
    """(J, 3) joint positions with every channel at zero (the file's axes and units)."""
    rest = np.zeros((len(bvh.joints), 3))
    for i, joint in enumerate(bvh.joints):
        rest[i] = joint.offset + (rest[joint.parent] if joint.parent >= 0 else 0.0)
    return rest


# ---- rig mapping ---------------------------------------------------------------------------------


def _base(name: str) -> str:
    """A joint name without namespace (`Character1:`, `mixamorig:`, `mixamorig` run together) or case."""
    return re.sub(r"^mixamorig\d*_?", "", name.rsplit(":", 1)[-1], flags=re.IGNORECASE).lower()


@dataclass
class RigMapping:
    rig: str
    joint_of: list[int | None]   # per SMPL joint: the BVH joint index, or None


def detect_rig(bvh: Bvh) -> RigMapping:
    index = {}
    for i, j in enumerate(bvh.joints):
        index.setdefault(_base(j.name), i)
    best = None
    for rig, spec in RIGS.items():
        found = {smpl: index.get(name.lower()) for smpl, name in spec["map"].items()}
        missing = [spec["map"][s] for s in REQUIRED if found.get(s) is None]
        score = sum(v is not None for v in found.values()) + sum(n.lower() in index for n in spec["signature"])
        if best is None or (not missing, score) > (not best[2], best[1]):
            best = (rig, score, missing, found)
    rig, _, missing, found = best
    if missing:
        root = bvh.joints[0]
        raise InputError(bvh.path, None, f"line {root.line}: the joint names match no known rig "
                                         f"({', '.join(RIGS)}); closest is {rig}, which lacks "
                                         f"{', '.join(missing)}; give --map MAP.json (BVH joint name -> "
                                         f"SMPL joint name, one of {', '.join(JOINT_NAMES)})")
    return RigMapping(rig, [found.get(name) for name in JOINT_NAMES])


def mapping_from_file(bvh: Bvh, map_path) -> RigMapping:
    data = read_json(map_path, "joint map")
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise InputError(map_path, None, "expected a JSON object of BVH joint name -> SMPL joint name")
    exact = {j.name: i for i, j in enumerate(bvh.joints)}
    loose = {}
    for i, j in enumerate(bvh.joints):
        loose.setdefault(_base(j.name), i)
    joint_of: list[int | None] = [None] * N_JOINTS
    for bvh_name, smpl_name in data.items():
        if smpl_name not in JOINT_NAMES:
            raise InputError(map_path, bvh_name, f"maps to {smpl_name!r}; expected one of {', '.join(JOINT_NAMES)}")
        i = exact.get(bvh_name, loose.get(_base(bvh_name)))
        if i is None:
            raise InputError(map_path, bvh_name, f"no such joint in {bvh.path}")
        k = JOINT_NAMES.index(smpl_name)
        if joint_of[k] is not None:
            raise InputError(map_path, bvh_name, f"{smpl_name!r} is already mapped from "
                                                 f"{bvh.joints[joint_of[k]].name!r}")
        joint_of[k] = i
    if joint_of[0] is None:
        raise InputError(map_path, None, "no BVH joint maps to 'pelvis' (it carries the root and the translation)")
    return RigMapping(str(Path(map_path).name), joint_of)


def _check_tree(bvh: Bvh, mapping: RigMapping, source) -> None:
    """Each mapped SMPL joint's BVH joint must lie below its nearest mapped SMPL ancestor's."""
    for k in range(1, N_JOINTS):
        b = mapping.joint_of[k]
        if b is None:
            continue
        a = SMPL_PARENTS[k]
        while mapping.joint_of[a] is None:
            a = SMPL_PARENTS[a]
        up, target = bvh.joints[b].parent, mapping.joint_of[a]
        while up >= 0 and up != target:
            up = bvh.joints[up].parent
        if up != target:
            raise InputError(source, None, f"line {bvh.joints[b].line}: {bvh.joints[b].name!r} (SMPL {JOINT_NAMES[k]}) "
                                           f"is not below {bvh.joints[target].name!r} (SMPL {JOINT_NAMES[a]}) "
                                           f"in the BVH hierarchy")


# ---- axes, units, rest alignment -------------------------------------------------------------------


def _snap(v: np.ndarray) -> np.ndarray:
    """The signed coordinate axis nearest to v."""
    k = int(np.argmax(np.abs(v)))
    out = np.zeros(3)
    out[k] = np.sign(v[k]) or 1.0
    return out


def world_rotation(bvh: Bvh, rest: np.ndarray, mapping: RigMapping, up: str | None) -> tuple[np.ndarray, str]:
    """A (3, 3) taking the file's axes to y up, +x left, facing +z; and the up axis's name."""
    j = {name: mapping.joint_of[JOINT_NAMES.index(name)] for name in ("pelvis", "head", "l_hip", "r_hip",
                                                                       "l_shoulder", "r_shoulder")}
    if up is None:
        if j["head"] is None:
            raise InputError(bvh.path, None, "no joint maps to 'head' to tell which axis is up; give --up")
        up_v = _snap(rest[j["head"]] - rest[j["pelvis"]])
    else:
        if up not in UPS:
            raise InputError(None, "--up", f"expected one of {', '.join(UPS)}, got {up!r}")
        up_v = np.eye(3)[UPS.index(up)]
    left = np.zeros(3)
    for a, b in (("l_hip", "r_hip"), ("l_shoulder", "r_shoulder")):
        if j[a] is not None and j[b] is not None:
            left += rest[j[a]] - rest[j[b]]
    left[int(np.argmax(np.abs(up_v)))] = 0.0
    if not np.any(np.abs(left) > 1e-9):
        raise InputError(bvh.path, None, "cannot tell left from right: no left/right hip or shoulder pair "
                                         "apart across the up axis in the rest pose")
    left_v = _snap(left)
    name = ("-" if up_v.sum() < 0 else "") + UPS[int(np.argmax(np.abs(up_v)))]
    return np.stack([left_v, up_v, np.cross(left_v, up_v)]), name


def leg_length(rest: np.ndarray, mapping: RigMapping) -> float:
    """Mean rest thigh + shank length in file units."""
    lengths = []
    for hip, knee, ankle in ((1, 4, 7), (2, 5, 8)):
        b = [mapping.joint_of[k] for k in (hip, knee, ankle)]
        if None not in b:
            lengths.append(np.linalg.norm(rest[b[1]] - rest[b[0]]) + np.linalg.norm(rest[b[2]] - rest[b[1]]))
    return float(np.mean(lengths)) if lengths else 0.0


def choose_units(bvh: Bvh, leg: float, units: str | None) -> str:
    if units is not None:
        if units not in UNITS:
            raise InputError(None, "--units", f"expected one of {', '.join(UNITS)}, got {units!r}")
        return units
    if not leg > 0:
        raise InputError(bvh.path, None, "cannot tell the units: the rest legs have no length; give --units")
    best = min(UNITS, key=lambda u: abs(np.log(leg * UNITS[u] / ADULT_LEG_M)))
    metres = leg * UNITS[best]
    if not LEG_RANGE_M[0] <= metres <= LEG_RANGE_M[1]:
        raise InputError(bvh.path, None, f"cannot tell the units: rest thigh + shank is {leg:g} file units, no unit "
                                         f"({', '.join(UNITS)}) makes that a human leg; give --units")
    return best


def _smallest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation of least angle taking unit vector a onto unit vector b."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _best_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Kabsch: the rotation R minimising sum |R a_i - b_i|^2 over rows of unit vectors."""
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def rest_alignment(rest_w: np.ndarray, mapping: RigMapping, skeleton: Skeleton) -> np.ndarray:
    """(24, 3, 3) C_j: SMPL rest bone directions out of joint j -> the BVH's rest directions."""
    smpl = np.asarray(skeleton.rest_joints, dtype=np.float64)
    children = [[c for c in range(N_JOINTS) if SMPL_PARENTS[c] == k] for k in range(N_JOINTS)]

    def mapped_below(k):
        out = []
        for c in children[k]:
            out.extend([c] if mapping.joint_of[c] is not None else mapped_below(c))
        return out

    align = np.empty((N_JOINTS, 3, 3))
    for k in range(N_JOINTS):
        inherited = align[SMPL_PARENTS[k]] if k else np.eye(3)
        if mapping.joint_of[k] is None:
            align[k] = inherited
            continue
        pairs = []
        for c in mapped_below(k):
            s = smpl[c] - smpl[k]
            b = rest_w[mapping.joint_of[c]] - rest_w[mapping.joint_of[k]]
            if np.linalg.norm(s) > 1e-6 and np.linalg.norm(b) > 1e-6:
                pairs.append((s / np.linalg.norm(s), b / np.linalg.norm(b)))
        if not pairs:
            align[k] = inherited
        elif len(pairs) == 1:  # the parent's alignment, then the smallest swing that is still needed
            align[k] = _smallest_rotation(inherited @ pairs[0][0], pairs[0][1]) @ inherited
        else:
            align[k] = _best_rotation(np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))
    return align


@dataclass
class BvhMotion:
    data: MotionData
    rig: str
    units: str
    up: str
    leg_m: float
    unmapped_bvh: list[str]
    unmapped_smpl: list[str]

    def summary(self) -> dict:
        return {"rig": self.rig, "units": self.units, "up": self.up, "leg_m": round(self.leg_m, 3),
                "unmapped_bvh": self.unmapped_bvh, "unmapped_smpl": self.unmapped_smpl}


def load_bvh_motion(path, skeleton: Skeleton, map_path=None, units: str | None = None, up: str | None = None,
                    target_fps: float = FPS) -> BvhMotion:
    """A .bvh file -> SMPL local rotations (root global) and pelvis translation at target_fps, y up."""
    bvh = read_bvh(path)
    mapping = mapping_from_file(bvh, map_path) if map_path is not None else detect_rig(bvh)
    _check_tree(bvh, mapping, map_path or path)
    rest = rest_positions(bvh)
    world, up_name = world_rotation(bvh, rest, mapping, up)
    leg = leg_length(rest, mapping)
    unit = choose_units(bvh, leg, units)
    scale = UNITS[unit]
    align = rest_alignment(rest @ world.T * scale, mapping, skeleton)
    axis_angle, tran = [], []
    for start in range(0, bvh.motion.shape[0], CHUNK_FRAMES):
        glob, pos = bvh_forward(bvh, slice(start, start + CHUNK_FRAMES))
        glob = world @ glob @ world.T
        smpl_glob = np.empty((glob.shape[0], N_JOINTS, 3, 3))
        for k in range(N_JOINTS):
            b = mapping.joint_of[k]
            smpl_glob[:, k] = glob[:, b] @ align[k] if b is not None else smpl_glob[:, SMPL_PARENTS[k]]
        local = np.swapaxes(smpl_glob[:, [max(p, 0) for p in SMPL_PARENTS]], -1, -2) @ smpl_glob
        local[:, 0] = smpl_glob[:, 0]
        axis_angle.append(matrix_to_axis_angle(local))
        tran.append(pos[:, mapping.joint_of[0]] @ world.T * scale)
    source_fps = 1.0 / bvh.frame_time
    pose, tran = resample(np.concatenate(axis_angle), np.concatenate(tran), source_fps, target_fps)
    if pose.shape[0] < 2:
        raise InputError(path, None, f"only {pose.shape[0]} frame at {target_fps:g} fps; expected at least 2")
    used = set(b for b in mapping.joint_of if b is not None)
    return BvhMotion(MotionData(pose, tran, None, target_fps, source_fps), mapping.rig, unit, up_name,
                     leg * scale, [j.name for i, j in enumerate(bvh.joints) if i not in used],
                     [JOINT_NAMES[k] for k in range(N_JOINTS) if mapping.joint_of[k] is None])
