#!/usr/bin/env python3
"""Renders a tasktokens recording to an MP4, a GIF and a contact-sheet PNG.

A recording (`tasktokens demo` writes `demo_out/demo.safetensors`, `examples/mujoco`
`--record FILE` writes the same format) holds every body's world pose per frame. This script
draws the character's MJCF geoms at those poses with MuJoCo's offscreen renderer (EGL, or
OSMesa with MUJOCO_GL=osmesa) and pipes the frames into ffmpeg. Nothing is simulated here: the
same picture comes from a rapier run and a MuJoCo run, so the two can be compared side by side.

    python tools/render/render.py demo_out/demo.safetensors --out demo_out/video
    python tools/render/render.py demo_out/demo.safetensors --beside mujoco.safetensors

Needs: `pip install mujoco numpy`, ffmpeg on PATH (Debian: `apt-get install ffmpeg`), and an
offscreen GL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri).
"""

import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402 (MUJOCO_GL must be set first)
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
DTYPES = {"F32": np.float32, "I32": np.int32}


def fail(message):
    print(f"render.py: {message}", file=sys.stderr)
    sys.exit(1)


def load_recording(path):
    """The recording's tensors and metadata (layout: trainer/src/export/recording.rs)."""
    data = Path(path).read_bytes()
    if len(data) < 8:
        fail(f"{path}: not a safetensors file (shorter than 8 bytes)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        fail(f"{path}: the header length {n} runs past the end of the file")
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    if meta.get("format") != "tasktokens-recording":
        fail(f"{path}: metadata format is {meta.get('format')!r}, not 'tasktokens-recording'")
    base = 8 + n
    tensors = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        dtype = DTYPES.get(info["dtype"])
        if dtype is None:
            continue
        tensors[name] = np.frombuffer(data[base + start : base + end], dtype=dtype).reshape(
            info["shape"]
        )
    for name in ("position", "rotation"):
        if name not in tensors:
            fail(f"{path}: no tensor `{name}`")
    return tensors, meta


def build_model(mjcf):
    """The character's MJCF with a checkered floor and a light added for the picture."""
    spec = mujoco.MjSpec.from_file(str(mjcf))
    spec.add_texture(
        name="tt_floor",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.32, 0.36, 0.40],
        rgb2=[0.24, 0.27, 0.30],
        width=512,
        height=512,
    )
    material = spec.add_material(name="tt_floor", texrepeat=[1, 1], texuniform=True)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "tt_floor"
    planes = [g for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_PLANE]
    if planes:
        for g in planes:
            g.material = "tt_floor"
            g.size = [100.0, 100.0, 0.5]
    else:
        spec.worldbody.add_geom(
            type=mujoco.mjtGeom.mjGEOM_PLANE, size=[100.0, 100.0, 0.5], material="tt_floor"
        )
    spec.add_texture(
        name="tt_sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.55, 0.68, 0.82],
        rgb2=[0.12, 0.14, 0.18],
        width=256,
        height=1536,
    )
    for g in spec.geoms:
        if g.type != mujoco.mjtGeom.mjGEOM_PLANE:
            g.rgba = [0.80, 0.62, 0.45, 1.0]  # the character, warm against the grey floor
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
    spec.worldbody.add_light(
        pos=[0, 0, 8],
        dir=[0.2, 0.3, -1],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        castshadow=True,
    )
    return spec.compile()


def rotation_matrix(wxyz):
    """The 3x3 rotation matrix of a unit quaternion given w, x, y, z (MuJoCo's order)."""
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(wxyz, dtype=np.float64))
    return m.reshape(3, 3)


class Poser:
    """Puts the model's geoms where the recording's bodies are."""

    def __init__(self, model, body_names):
        self.model = model
        self.data = mujoco.MjData(model)
        mujoco.mj_forward(model, self.data)
        ids = []
        for name in body_names:
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if b < 0:
                fail(f"the MJCF has no body `{name}` (the recording's skeleton)")
            ids.append(b)
        self.body_ids = ids
        self.geoms = [
            (k, g)
            for k, b in enumerate(ids)
            for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b])
        ]
        self.geom_rot = {g: rotation_matrix(model.geom_quat[g]) for _, g in self.geoms}

    def pose(self, positions, rotations):
        """`rotations` as the recording stores them: x, y, z, w."""
        d = self.data
        body_rot = [rotation_matrix(np.roll(q, 1)) for q in rotations]
        for k, b in enumerate(self.body_ids):
            d.xpos[b] = positions[k]
            d.xmat[b] = body_rot[k].reshape(9)
        for k, g in self.geoms:
            r = body_rot[k]
            d.geom_xpos[g] = positions[k] + r @ self.model.geom_pos[g]
            d.geom_xmat[g] = (r @ self.geom_rot[g]).reshape(9)


def add_marker(scene, point, rgba):
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(
        scene.geoms[scene.ngeom],
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=np.array([0.06, 0.0, 0.0]),
        pos=np.asarray(point, dtype=np.float64),
        mat=np.eye(3).reshape(9),
        rgba=np.asarray(rgba, dtype=np.float32),
    )
    scene.ngeom += 1


def ffmpeg(args, stdin=None):
    cmd = ["ffmpeg", "-hide_banner", "-loglevel", "error", "-y", *args]
    result = subprocess.run(cmd, input=stdin)
    if result.returncode != 0:
        fail(f"ffmpeg failed: {' '.join(cmd)}")


def render_frames(path, args):
    """The recording's frames from --start for --seconds as RGB arrays, and its frame time."""
    tensors, meta = load_recording(path)
    names = json.loads(meta["body_names"])
    frame_time = float(meta.get("frame_time", 1.0 / 30.0))
    positions, rotations = tensors["position"], tensors["rotation"]
    frames = positions.shape[0]
    first = min(frames, int(round(args.start / frame_time)))
    last = frames
    if args.seconds is not None:
        last = min(frames, first + int(round(args.seconds / frame_time)))
    if last <= first:
        fail(f"{path}: no frames to render ({frames} frames, --start {args.start}, "
             f"--seconds {args.seconds})")
    markers = {}
    for point, f in zip(tensors.get("marker", []), tensors.get("marker_frame", [])):
        markers.setdefault(int(f), []).append(point)
    label = tensors.get("label")

    model = build_model(args.mjcf)
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, args.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, args.height)
    poser = Poser(model, names)
    renderer = mujoco.Renderer(model, args.height, args.width)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.azimuth, camera.elevation, camera.distance = args.azimuth, -15.0, args.distance
    colours = [[0.95, 0.55, 0.15, 1.0], [0.2, 0.75, 0.35, 1.0], [0.85, 0.2, 0.25, 1.0]]
    raw = []
    lookat = np.zeros(3)
    for f in range(first, last):
        poser.pose(positions[f], rotations[f])
        # The camera follows the pelvis over the ground, smoothed so that the gait does not
        # shake it.
        target = np.array([positions[f, 0, 0], positions[f, 0, 1], 0.8])
        lookat += 0.15 * (target - lookat) if f > first else target - lookat
        camera.lookat[:] = lookat
        renderer.update_scene(poser.data, camera)
        which = int(label[f]) if label is not None and label[f] >= 0 else -1
        for point in markers.get(f, []):
            add_marker(renderer.scene, point, colours[which % len(colours)])
        raw.append(renderer.render().copy())
    renderer.close()
    labels = json.loads(meta.get("labels", "[]"))
    print(f"{path}: frames {first}-{last - 1} of {frames} ({round(1.0 / frame_time)} Hz), "
          f"labels: {', '.join(labels) if labels else 'none'}")
    return raw, frame_time, first


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("recording", help="a tasktokens recording (.safetensors)")
    p.add_argument("--beside", help="a second recording, drawn to the right of the first over "
                   "the same seconds (e.g. the same models in another simulator)")
    p.add_argument("--mjcf", default=str(ROOT / "trainer/assets/humanoid.xml"),
                   help="the character's MJCF (default: the shipped humanoid)")
    p.add_argument("--out", help="output folder (default: beside the recording)")
    p.add_argument("--name", help="file stem (default: the recording's)")
    p.add_argument("--width", type=int, default=480, help="width of one view (pixels)")
    p.add_argument("--height", type=int, default=360, help="height (pixels)")
    p.add_argument("--start", type=float, default=0.0, help="first second to render")
    p.add_argument("--seconds", type=float, help="how many seconds (default: to the end)")
    p.add_argument("--sheet", type=int, default=8, help="frames on the contact sheet")
    p.add_argument("--gif-width", type=int, help="GIF width (default: half the video's)")
    p.add_argument("--gif-fps", type=int, default=15, help="GIF frame rate")
    p.add_argument("--azimuth", type=float, default=135.0, help="camera azimuth (degrees)")
    p.add_argument("--distance", type=float, default=3.5, help="camera distance (m)")
    args = p.parse_args()

    if shutil.which("ffmpeg") is None:
        fail("ffmpeg is not on PATH (Debian: apt-get install ffmpeg)")
    raw, frame_time, first = render_frames(args.recording, args)
    if args.beside:
        other, other_time, _ = render_frames(args.beside, args)
        if abs(other_time - frame_time) > 1e-9:
            fail(f"{args.beside} has frame time {other_time}, {args.recording} {frame_time}")
        n = min(len(raw), len(other))
        bar = np.full((raw[0].shape[0], 4, 3), 255, dtype=np.uint8)  # a white line between views
        raw = [np.concatenate([a, bar, b], axis=1) for a, b in zip(raw[:n], other[:n])]
    fps = round(1.0 / frame_time)

    out = Path(args.out) if args.out else Path(args.recording).parent
    out.mkdir(parents=True, exist_ok=True)
    stem = args.name or Path(args.recording).stem
    mp4, gif, sheet = out / f"{stem}.mp4", out / f"{stem}.gif", out / f"{stem}_sheet.png"
    video = np.stack(raw).tobytes()
    height, width = raw[0].shape[:2]
    rawvideo = ["-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}", "-r", str(fps),
                "-i", "-"]
    ffmpeg([*rawvideo, "-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "23", str(mp4)], video)
    gif_width = args.gif_width or width // 2
    ffmpeg([*rawvideo, "-vf",
            f"fps={args.gif_fps},scale={gif_width}:-1:flags=lanczos,split[a][b];"
            "[a]palettegen=max_colors=64[p];[b][p]paletteuse=dither=bayer", str(gif)], video)
    picks = np.linspace(0, len(raw) - 1, num=max(1, min(args.sheet, len(raw)))).round()
    picks = picks.astype(int)
    cols = min(4, len(picks)) if not args.beside else min(2, len(picks))
    rows = -(-len(picks) // cols)
    tiles = [raw[i] for i in picks] + [np.zeros_like(raw[0])] * (rows * cols - len(picks))
    gap = 12  # black space between the tiles
    tiles = [np.pad(t, ((0, gap), (0, gap), (0, 0))) for t in tiles]
    grid = np.concatenate(
        [np.concatenate(tiles[r * cols : (r + 1) * cols], axis=1) for r in range(rows)], axis=0
    )[:-gap, :-gap]
    ffmpeg(["-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{grid.shape[1]}x{grid.shape[0]}",
            "-i", "-", "-frames:v", "1", str(sheet)], grid.tobytes())
    seconds = ", ".join(f"{(first + i) * frame_time:.1f}" for i in picks)
    print(f"wrote {mp4}, {gif} and {sheet} (contact sheet at {seconds} s)")


if __name__ == "__main__":
    main()
