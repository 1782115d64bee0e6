"""Render depth maps of a BVH animation with Blender (bpy), headless.

Usage: python render_depth.py JOB.json

JOB.json is written by `neft render --engine blender`:
  scene        camera (orthographic, side view), near/far (mm from the camera plane)
               and the body (capsules and ellipsoids between named joints)
  bvh          the animation, imported with Blender's own BVH importer
  frames       BVH frame indices (0-based) to render
  out_dir      frame_NNNN.png files go here (16-bit grayscale, near = bright,
               background 0); frames already there are skipped
  zero_root    remove the root's animation (pose in its own root frame)
  joints       {name: parent name or null} of the skeleton
  check        {frame: {joint: [x, y, z]}} reference positions from the pipeline's
               own forward kinematics; the import must agree with them
  threads      render threads (0 = automatic)
  placement    null, or for a rig in other units or with its travel removed:
               {"scale": mm per file unit, "shifts": [[x, y, z] per BVH frame]};
               the armature's world matrix at frame f is then
               Translation(-shifts[f]) @ Scale(scale)

Depth is rendered with Cycles (works without a display, unlike EEVEE and
Workbench), one sample per pixel through the pixel centre, by an emission
material whose strength is the camera's view-Z depth mapped from [near, far]
to [1, 0]; the world is black and colour management is raw, so the PNG holds
the mapped depth directly.

Progress goes to stdout as JSON lines ({"event": ...}); errors as
{"event": "error", "message": ...} with exit status 1.
"""

import json
import math
import os
import re
import sys
import time
import traceback


def emit(**event):
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def capsule_coords(length, radius, segments, rings):
    """Vertex coordinates of a capsule along +Z from 0 to length.

    Layout: bottom pole, `rings` latitude rings of the lower hemisphere (from the
    pole upwards, the last one the equator at z=0), the same mirrored for the
    upper hemisphere (equator at z=length first), top pole.
    """
    coords = [(0.0, 0.0, -radius)]
    for k in range(1, rings + 1):
        phi = -math.pi / 2 + (math.pi / 2) * k / rings
        rr, z = radius * math.cos(phi), radius * math.sin(phi)
        for s in range(segments):
            a = 2 * math.pi * s / segments
            coords.append((rr * math.cos(a), rr * math.sin(a), z))
    for k in range(rings):
        phi = (math.pi / 2) * k / rings
        rr, z = radius * math.cos(phi), length + radius * math.sin(phi)
        for s in range(segments):
            a = 2 * math.pi * s / segments
            coords.append((rr * math.cos(a), rr * math.sin(a), z))
    coords.append((0.0, 0.0, length + radius))
    return coords


def capsule_faces(segments, rings):
    n_rings = 2 * rings
    faces = []
    for s in range(segments):
        faces.append((0, 1 + (s + 1) % segments, 1 + s))
    for r in range(n_rings - 1):
        base0, base1 = 1 + r * segments, 1 + (r + 1) * segments
        for s in range(segments):
            s1 = (s + 1) % segments
            faces.append((base0 + s, base0 + s1, base1 + s1, base1 + s))
    top = 1 + n_rings * segments
    last = 1 + (n_rings - 1) * segments
    for s in range(segments):
        faces.append((last + s, last + (s + 1) % segments, top))
    return faces


def process_gone(pid):
    """Whether no process `pid` runs (a permission error means one does)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:
        return False
    return False


def remove_stale_frames(out_dir):
    """Remove the half-written frames (".frame_NNNN.PID.tmp.png") of killed runs."""
    for name in os.listdir(out_dir):
        m = re.fullmatch(r"\.frame_\d+\.(\d+)\.tmp\.png", name)
        path = os.path.join(out_dir, name)
        if m and process_gone(int(m.group(1))) and os.path.isfile(path) and not os.path.islink(path):
            os.remove(path)


def main(job_path):
    import bpy
    from mathutils import Matrix, Vector

    with open(job_path) as f:
        job = json.load(f)
    scene_desc = job["scene"]
    cam_desc = scene_desc["camera"]
    near, far = float(scene_desc["near"]), float(scene_desc["far"])
    out_dir = job["out_dir"]
    frames = [int(x) for x in job["frames"]]
    parents = job["joints"]
    os.makedirs(out_dir, exist_ok=True)
    remove_stale_frames(out_dir)

    todo = [f for f in frames if not os.path.exists(os.path.join(out_dir, "frame_%04d.png" % f))]
    emit(event="start", total=len(frames), todo=len(todo))

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene

    # Identity axis conversion: Blender's world is the BVH file's own frame, in its units.
    bpy.ops.import_anim.bvh(
        filepath=job["bvh"],
        global_scale=1.0,
        frame_start=1,
        use_fps_scale=False,
        update_scene_fps=False,
        update_scene_duration=True,
        rotate_mode="NATIVE",
        axis_forward="Y",
        axis_up="Z",
    )
    arm = next((o for o in scene.objects if o.type == "ARMATURE"), None)
    if arm is None:
        raise RuntimeError("%s: Blender's BVH importer produced no armature" % job["bvh"])
    action = arm.animation_data.action if arm.animation_data else None
    # BVH frame 0 is the action's first key (the importer starts at frame 1).
    first_key = int(round(action.frame_range[0])) if action is not None else 1

    placement = job.get("placement")

    def go_to(bvh_frame):
        scene.frame_set(first_key + bvh_frame)
        if placement:
            shift = placement["shifts"][bvh_frame]
            arm.matrix_world = Matrix.Translation(-Vector(shift)) @ Matrix.Scale(
                float(placement["scale"]), 4
            )

    if job.get("zero_root"):
        root = next(b.name for b in arm.pose.bones if b.parent is None)
        if action is not None:
            prefix = 'pose.bones["%s"].' % root
            for fc in list(action.fcurves):
                if fc.data_path.startswith(prefix):
                    action.fcurves.remove(fc)
        pb = arm.pose.bones[root]
        pb.location = (0.0, 0.0, 0.0)
        pb.rotation_quaternion = (1.0, 0.0, 0.0, 0.0)
        pb.rotation_euler = (0.0, 0.0, 0.0)

    def joint_positions():
        mw = arm.matrix_world
        out = {}
        for name, parent in parents.items():
            pb = arm.pose.bones.get(name)
            if pb is not None:
                out[name] = mw @ pb.head
            elif parent is not None and parent in arm.pose.bones:
                # An end site: the tail of its parent's bone.
                out[name] = mw @ arm.pose.bones[parent].tail
        return out

    # The import must reproduce the pipeline's forward kinematics.
    worst = (0.0, None, None)
    for frame, ref in job.get("check", {}).items():
        go_to(int(frame))
        pos = joint_positions()
        for name, p in ref.items():
            if name not in pos:
                raise RuntimeError("joint %s not found in the imported armature" % name)
            d = (pos[name] - Vector(p)).length
            if d > worst[0]:
                worst = (d, name, frame)
    emit(event="check", max_error=worst[0], joint=worst[1], frame=worst[2])
    tolerance = float(job.get("check_tolerance", 2.0))
    if worst[0] > tolerance:
        raise RuntimeError(
            "Blender's BVH import disagrees with the pipeline's forward kinematics: "
            "joint %s at frame %s is %.2f off (tolerance %.2f)" % (worst[1], worst[2], worst[0], tolerance)
        )

    # Depth material: emission = clamp((far - z) / (far - near)).
    mat = bpy.data.materials.new("depth")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    cam_data = nt.nodes.new("ShaderNodeCameraData")
    remap = nt.nodes.new("ShaderNodeMapRange")
    remap.clamp = True
    remap.inputs["From Min"].default_value = near
    remap.inputs["From Max"].default_value = far
    remap.inputs["To Min"].default_value = 1.0
    remap.inputs["To Max"].default_value = 0.0
    emission = nt.nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    output = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(cam_data.outputs["View Z Depth"], remap.inputs["Value"])
    nt.links.new(remap.outputs["Result"], emission.inputs["Color"])
    nt.links.new(emission.outputs["Emission"], output.inputs["Surface"])

    segments, rings = 48, 12
    faces = capsule_faces(segments, rings)

    def new_solid(name, length, radius):
        mesh = bpy.data.meshes.new(name)
        mesh.from_pydata(capsule_coords(length, radius, segments, rings), [], faces)
        mesh.materials.append(mat)
        obj = bpy.data.objects.new(name, mesh)
        scene.collection.objects.link(obj)
        return obj

    parts = []
    for part in scene_desc["body"]["parts"]:
        if part["kind"] == "capsule":
            parts.append((part, new_solid(part["name"], 1.0, part["radius"])))
        elif part["kind"] == "ellipsoid":
            parts.append((part, new_solid(part["name"], 0.0, 1.0)))
        else:
            raise RuntimeError("unknown body part kind %r" % part["kind"])

    def place_body(pos):
        for part, obj in parts:
            if part["kind"] == "capsule":
                a, b = pos[part["from"]], pos[part["to"]]
                axis = b - a
                length = axis.length
                flat = [c for v in capsule_coords(length, part["radius"], segments, rings) for c in v]
                obj.data.vertices.foreach_set("co", flat)
                obj.data.update()
                if length > 1e-9:
                    rot = Vector((0.0, 0.0, 1.0)).rotation_difference(axis / length).to_matrix().to_4x4()
                else:
                    rot = Matrix.Identity(4)
                obj.matrix_world = Matrix.Translation(a) @ rot
            else:
                c = part["center"]
                centre = pos[c["a"]].lerp(pos[c["b"]], c["t"])
                up = pos[part["up_to"]] - pos[part["up_from"]]
                up = up.normalized() if up.length > 1e-12 else Vector((0.0, 1.0, 0.0))
                side = pos[part["side_to"]] - pos[part["side_from"]]
                side = side - up * side.dot(up)
                if side.length < 1e-6:
                    side = up.orthogonal()
                side = side.normalized()
                third = side.cross(up)
                r = part["radii"]
                m = Matrix.Identity(4)
                for k, v in enumerate((side * r[0], up * r[1], third * r[2])):
                    m[0][k], m[1][k], m[2][k] = v.x, v.y, v.z
                m[0][3], m[1][3], m[2][3] = centre.x, centre.y, centre.z
                obj.matrix_world = m

    # Camera: Blender cameras look down their local -Z with +Y up.
    cam = bpy.data.cameras.new("camera")
    cam.type = "ORTHO"
    cam.ortho_scale = max(cam_desc["width_mm"], cam_desc["height_mm"])
    cam.sensor_fit = "AUTO"
    cam.clip_start = 0.1
    cam.clip_end = far * 2.0 + 1000.0
    cam_obj = bpy.data.objects.new("camera", cam)
    scene.collection.objects.link(cam_obj)
    right, up, view, pos = (Vector(cam_desc[k]) for k in ("right", "up", "view", "position"))
    m = Matrix.Identity(4)
    for k, v in enumerate((right, up, -view)):
        m[0][k], m[1][k], m[2][k] = v.x, v.y, v.z
    m[0][3], m[1][3], m[2][3] = pos.x, pos.y, pos.z
    cam_obj.matrix_world = m
    scene.camera = cam_obj

    world = bpy.data.worlds.new("black")
    world.use_nodes = False
    world.color = (0.0, 0.0, 0.0)
    scene.world = world

    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x = int(cam_desc["width_px"])
    r.resolution_y = int(cam_desc["height_px"])
    r.resolution_percentage = 100
    r.film_transparent = False
    r.dither_intensity = 0.0
    r.use_compositing = False
    r.use_sequencer = False
    r.use_persistent_data = True
    r.use_file_extension = False
    threads = int(job.get("threads", 0))
    if threads > 0:
        r.threads_mode = "FIXED"
        r.threads = threads
    img = r.image_settings
    img.file_format = "PNG"
    img.color_mode = "BW"
    img.color_depth = "16"
    img.compression = 15
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = 1
    cy.use_adaptive_sampling = False
    cy.use_denoising = False
    cy.max_bounces = 0
    cy.pixel_filter_type = "BOX"
    cy.filter_width = 0.01
    cy.seed = 0
    scene.view_settings.view_transform = "Raw"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0

    done = len(frames) - len(todo)
    for f in todo:
        t0 = time.time()
        go_to(f)
        place_body(joint_positions())
        final = os.path.join(out_dir, "frame_%04d.png" % f)
        tmp = os.path.join(out_dir, ".frame_%04d.%d.tmp.png" % (f, os.getpid()))
        r.filepath = tmp
        bpy.ops.render.render(write_still=True)
        if not os.path.exists(tmp):
            raise RuntimeError("Blender did not write %s" % tmp)
        strip_png_metadata(tmp)
        os.replace(tmp, final)
        done += 1
        emit(event="frame", frame=f, done=done, total=len(frames), seconds=time.time() - t0)
    emit(event="done", total=len(frames))


# Chunks Blender adds that carry the date and render times: dropped so that the
# same scene gives byte-identical files.
_METADATA_CHUNKS = {b"tEXt", b"zTXt", b"iTXt", b"tIME", b"eXIf"}


def strip_png_metadata(path):
    with open(path, "rb") as fh:
        data = fh.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise RuntimeError("%s is not a PNG" % path)
    out = [data[:8]]
    i = 8
    while i < len(data):
        length = int.from_bytes(data[i : i + 4], "big")
        kind = data[i + 4 : i + 8]
        end = i + 12 + length
        if kind not in _METADATA_CHUNKS:
            out.append(data[i:end])
        i = end
    with open(path, "wb") as fh:
        fh.write(b"".join(out))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        emit(event="error", message="usage: render_depth.py JOB.json")
        sys.exit(2)
    try:
        import bpy  # noqa: F401
    except Exception as e:  # pragma: no cover - depends on the installation
        emit(event="error", message="cannot import bpy (Blender's Python module): %s" % e)
        sys.exit(3)
    try:
        main(sys.argv[1])
    except Exception as e:
        emit(event="error", message="%s\n%s" % (e, traceback.format_exc()))
        sys.exit(1)
