"""`mpx synth-motion` (procedural motions) and `mpx synth-imu` (virtual IMUs and targets from a motion)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

from reference_runtime.constants import FPS
from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, check_output_path, print_json, save_npz
from reference_runtime.body.rotations import matrix_to_axis_angle
from reference_runtime.body.skeleton import load_skeleton, resolve_skeleton

from mobileposer_export.motion.amass import FRAMES, load_body_model, load_motion
from mobileposer_export.motion.bvh import UNITS, UPS, load_bvh_motion
from mobileposer_export.synth.imu import synthesize
from mobileposer_export.synth.motion import KINDS, generate, scaled_skeleton
from mobileposer_export.cli_options import JsonFlag


def synth_motion(
    out: Path = typer.Option(..., "--out", help="MOTION.npz to write (poses, trans, mocap_framerate, contact)."),
    kind: str = typer.Option("walk", help=f"One of: {', '.join(KINDS)}."),
    seconds: float = typer.Option(20.0, min=1.0, help="Length (at least; segments finish whole)."),
    seed: int = typer.Option(0, help="Seed: the same seed gives the same motion."),
    height: float = typer.Option(None, min=1.2, max=2.2, help="Body height in m (default: the default skeleton)."),
    skeleton: Path = typer.Option(None, help="Skeleton JSON to animate instead of the default one."),
    skeleton_out: Path = typer.Option(None, help="Also write the skeleton used, as JSON, for synth-imu --skeleton."),
    as_json: JsonFlag = False,
):
    """Generate a procedural motion (y up, +x left, facing +z, 30 fps) with ground-truth contacts.

    Example: mpx synth-motion --kind walk --seconds 20 --seed 3 --out walk.npz
    """
    if kind not in KINDS:
        raise InputError(None, "--kind", f"expected one of {', '.join(KINDS)}, got {kind!r}")
    if skeleton is not None and height is not None:
        raise InputError(None, "--height", "give either --height or --skeleton, not both")
    check_output_path(out, (skeleton,))
    if skeleton_out is not None:
        check_output_path(skeleton_out, (skeleton, out), option="--skeleton-out")
    body = load_skeleton(skeleton) if skeleton is not None else (scaled_skeleton(height) if height else resolve_skeleton())
    motion = generate(kind, seconds, seed, skeleton=body)
    poses = matrix_to_axis_angle(motion.pose).reshape(motion.frames, -1).astype(np.float32)
    save_npz(out, {"poses": poses, "trans": motion.tran, "mocap_framerate": np.array(float(FPS)),
                   "contact": motion.contact.astype(np.float32), "rest_joints": body.rest_joints})
    if skeleton_out is not None:
        atomic_write(skeleton_out, lambda tmp: tmp.write_text(json.dumps(body.to_dict(), indent=1) + "\n"))
    joints = motion.joints()
    distance = float(np.linalg.norm(np.diff(motion.tran[:, [0, 2]], axis=0), axis=1).sum())
    summary = {"out": str(out), "kind": kind, "seed": seed, "frames": motion.frames, "fps": FPS,
               "skeleton": body.name, "distance_m": round(distance, 3),
               "contact_fraction": [round(float(v), 3) for v in motion.contact.mean(axis=0)],
               "lowest_point_m": round(float(joints[..., 1].min()), 4)}
    if as_json:
        print_json(summary)
    else:
        typer.echo(f"wrote {out}: {kind}, {motion.frames} frames at {FPS} fps, {distance:.1f} m travelled, "
                   f"skeleton {body.name}")


def synth_imu(
    motion: Path = typer.Argument(..., help="MOTION.npz: poses (T,72|156) axis-angle, trans (T,3), mocap_framerate; "
                                            "or MOTION.bvh (CMU, Mixamo, Xsens MVN, Rokoko rigs, or --map)."),
    out: Path = typer.Option(..., "--out", help="OUT.npz: imu, pose, joints, tran, contact (+ velocity)."),
    skeleton: Path = typer.Option(None, help="Skeleton JSON (default: the built-in adult)."),
    frame: str = typer.Option("yup", help="yup: already y up, +x left, facing +z; amass: apply the release's rotation "
                                          "(.npz only; a BVH's axes are detected, or --up)."),
    smpl: Path = typer.Option(None, help="Optional SMPL model (.npz/.pkl): shaped joints, vertex-attached sensors."),
    joint_map: Path = typer.Option(None, "--map", help="BVH only: JSON of BVH joint name -> SMPL joint name."),
    units: str = typer.Option(None, help=f"BVH only: {', '.join(UNITS)} (default: from the leg length)."),
    up: str = typer.Option(None, help=f"BVH only: the up axis, {', '.join(UPS)} (default: from the rest pose)."),
    as_json: JsonFlag = False,
):
    """Synthesise the five virtual IMUs (normalised model input) and training targets, as released.

    Examples:
      mpx synth-imu walk.npz --out walk_imu.npz
      mpx synth-imu take.bvh --out take_imu.npz
    """
    if frame not in FRAMES:
        raise InputError(None, "--frame", f"expected one of {', '.join(FRAMES)}, got {frame!r}")
    if smpl is not None and skeleton is not None:
        raise InputError(None, "--skeleton", "give either --skeleton or --smpl (the model defines the skeleton)")
    is_bvh = motion.suffix.lower() == ".bvh"
    if is_bvh and frame != "yup":
        raise InputError(None, "--frame", "applies to .npz motions; a BVH's axes are detected (or give --up)")
    for flag, value in (("--map", joint_map), ("--units", units), ("--up", up)):
        if value is not None and not is_bvh:
            raise InputError(None, flag, f"applies to .bvh motions only, got {motion}")
    check_output_path(out, (motion, skeleton, smpl, joint_map))
    body = load_body_model(smpl) if smpl is not None else None
    bvh = None
    if is_bvh:
        # a body model's joints define the skeleton the BVH rest pose is aligned to
        bvh = load_bvh_motion(motion, body.skeleton() if body is not None else resolve_skeleton(skeleton),
                              joint_map, units, up)
        data = bvh.data
        info = bvh.summary()
        unmapped_bvh, unmapped_smpl = (", ".join(info[k]) or "none" for k in ("unmapped_bvh", "unmapped_smpl"))
        typer.echo(f"{motion}: rig {info['rig']}, units {info['units']}, up {info['up']}; BVH joints not mapped "
                   f"(folded into the mapped joints below them, or dropped): {unmapped_bvh}; "
                   f"SMPL joints with no BVH joint (identity): {unmapped_smpl}", err=True)
    else:
        data = load_motion(motion, frame)
    if body is not None:
        joints, vertices = body.forward(data.pose, data.tran, data.betas)
        skel = body.skeleton(data.betas)
        result = synthesize(data.pose, data.tran, skel, vertices=vertices, joints=joints)
    else:
        skel = resolve_skeleton(skeleton)
        result = synthesize(data.pose, data.tran, skel)
    save_npz(out, {"imu": result["imu"], "pose": result["pose"], "joints": result["joints"], "tran": result["tran"],
                   "contact": result["contact"], "velocity": result["velocity"], "fps": np.array(float(FPS))})
    frames = result["imu"].shape[0]
    summary = {"out": str(out), "frames": frames, "fps": FPS, "source_fps": data.source_fps,
               "frame": "bvh" if bvh is not None else frame,
               "sensors": "smpl vertices" if smpl is not None else "bone points", "skeleton": skel.name,
               "contact_fraction": [round(float(v), 3) for v in result["contact"].mean(axis=0)],
               "max_acc_ms2": round(float(np.abs(result["acc"][:, :5]).max()), 2)}
    if bvh is not None:
        summary["bvh"] = bvh.summary()
    if as_json:
        print_json(summary)
    else:
        typer.echo(f"wrote {out}: {frames} frames at {FPS} fps (from {data.source_fps:g}), sensors on "
                   f"{summary['sensors']}, skeleton {skel.name}")


def register(app: typer.Typer) -> None:
    app.command("synth-motion")(synth_motion)
    app.command("synth-imu")(synth_imu)
