"""Import a BVH and/or a glb with Blender's own importers and report joint positions.

Usage (Blender's Python module `bpy`, e.g. from .venv):
    python import_check.py [--bvh FILE.bvh] [--glb FILE.glb] --frames 0,10,20 --out result.json

For each file, a fresh empty scene is made, the file imported with Blender's
importer, and for every requested animation frame (0-based, as in the file) the
world-space head of every pose bone is written to the JSON output:

    {"bvh": {"scene_frame_of_0": 1, "fps": 25.0, "frames": {"0": {"Hips": [x, y, z], ...}, ...}},
     "glb": {...}}

Coordinates are Blender's: metres, Z up. The conversions used by the importers:
- BVH (`import_anim.bvh`, axis_forward='-Z', axis_up='Y', global_scale=0.001 for
  files in millimetres): Blender (x, y, z) = 0.001 * (x, -z, y) of the file; the
  file's frame i is scene frame 1 + i (frame_start=1, no fps scaling).
- glTF (`import_scene.gltf`): +Y up metres to Z up, Blender (x, y, z) = (x, -z, y);
  a key at time t lands on scene frame t * fps, so the scene fps is set to the
  file's key rate first and frame i is scene frame i.
"""

import argparse
import json
import sys

import bpy


def reset_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)


def armature_object():
    arms = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    if len(arms) != 1:
        raise SystemExit(f"expected one armature after import, found {len(arms)}")
    return arms[0]


def bone_heads(arm, scene_frames):
    scene = bpy.context.scene
    out = {}
    for key, sf in scene_frames.items():
        scene.frame_set(sf)
        bpy.context.view_layer.update()
        mw = arm.matrix_world
        out[key] = {pb.name: list(mw @ pb.head) for pb in arm.pose.bones}
    return out


def check_bvh(path, frames, scale):
    reset_scene()
    bpy.ops.import_anim.bvh(
        filepath=path,
        global_scale=scale,
        frame_start=1,
        use_fps_scale=False,
        update_scene_fps=True,
        update_scene_duration=True,
        rotate_mode="NATIVE",
        axis_forward="-Z",
        axis_up="Y",
    )
    arm = armature_object()
    scene = bpy.context.scene
    return {
        "scene_frame_of_0": 1,
        "fps": scene.render.fps / scene.render.fps_base,
        "frames": bone_heads(arm, {str(f): 1 + f for f in frames}),
    }


def check_glb(path, frames, fps):
    reset_scene()
    scene = bpy.context.scene
    scene.render.fps = int(round(fps))
    scene.render.fps_base = 1.0
    bpy.ops.import_scene.gltf(filepath=path)
    arm = armature_object()
    # The importer assigns the animation as the armature's action; make sure it plays.
    return {
        "scene_frame_of_0": 0,
        "fps": scene.render.fps / scene.render.fps_base,
        "frames": bone_heads(arm, {str(f): f for f in frames}),
    }


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bvh")
    ap.add_argument("--glb")
    ap.add_argument("--frames", required=True, help="comma-separated 0-based frames")
    ap.add_argument("--bvh-scale", type=float, default=0.001, help="BVH units to metres (mm: 0.001)")
    ap.add_argument("--glb-fps", type=float, default=25.0, help="key rate of the glb (frames per second)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    frames = [int(x) for x in a.frames.split(",") if x.strip()]
    result = {"blender_version": bpy.app.version_string}
    if a.bvh:
        result["bvh"] = check_bvh(a.bvh, frames, a.bvh_scale)
    if a.glb:
        result["glb"] = check_glb(a.glb, frames, a.glb_fps)
    with open(a.out, "w") as f:
        json.dump(result, f)


if __name__ == "__main__":
    main(sys.argv[1:])
