//! glTF 2.0 binary (.glb) of an animation on the H3.6M skeleton.
//!
//! Layout: nodes 0..32 are the joints (node index = joint index, named as the
//! skeleton), each with its offset as translation; node 32 (`Body`) is a skinned
//! mesh of the depth renderer's body (capsules and ellipsoids, [`crate::mesh`]),
//! every part rigidly bound (weight 1) to one joint. One animation (`motion`) holds, per joint
//! with a child, a rotation channel and, for the root, a translation channel,
//! keyed at every frame (LINEAR), key k at exactly k frame times. glTF's units and
//! axes: metres, +Y up — the data is already Y up, so positions are the data's
//! millimetres × 0.001. The bind pose is the written rest pose ([`GlbOptions`]):
//! the H3.6M skeleton's own (arms straight up, both hands at one point), or a
//! T-pose (arms out to the sides), with offsets, rotations and the mesh's bind
//! rewritten so that every world position is the same (as the BVH writer does).

use crate::bvh::{rest_frames, Rest};
use crate::mesh::body_mesh;
use crate::skeletal::{has_children, rest_positions, SkeletalMotion};
use glam::{DQuat, DVec3};
use motion::fk::Pose;
use motion::skeleton::{children, JOINT_NAMES, NUM_JOINTS, OFFSETS_MM, PARENTS};
use serde_json::{json, Value};
use std::path::Path;

/// Millimetres → glTF metres.
pub const METRES_PER_MM: f64 = 0.001;

const FLOAT: u32 = 5126;
const UNSIGNED_BYTE: u32 = 5121;
const UNSIGNED_SHORT: u32 = 5123;
const UNSIGNED_INT: u32 = 5125;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;

struct Builder {
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl Builder {
    fn view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let mut v = json!({"buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()});
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        self.bin.extend_from_slice(bytes);
        self.views.push(v);
        self.views.len() - 1
    }

    /// A float accessor of `n`-component elements with exact min/max.
    fn floats(
        &mut self,
        data: &[f32],
        n: usize,
        kind: &str,
        target: Option<u32>,
        bounds: bool,
    ) -> usize {
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        let view = self.view(&bytes, target);
        let mut a = json!({"bufferView": view, "componentType": FLOAT, "count": data.len() / n, "type": kind});
        if bounds {
            let mut lo = vec![f32::INFINITY; n];
            let mut hi = vec![f32::NEG_INFINITY; n];
            for e in data.chunks(n) {
                for k in 0..n {
                    lo[k] = lo[k].min(e[k]);
                    hi[k] = hi[k].max(e[k]);
                }
            }
            a["min"] = json!(lo);
            a["max"] = json!(hi);
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }

    fn raw(
        &mut self,
        bytes: &[u8],
        component: u32,
        count: usize,
        kind: &str,
        target: u32,
    ) -> usize {
        let view = self.view(bytes, Some(target));
        self.accessors.push(
            json!({"bufferView": view, "componentType": component, "count": count, "type": kind}),
        );
        self.accessors.len() - 1
    }
}

fn quat_f32(q: DQuat) -> [f32; 4] {
    let q = q.normalize();
    [q.x as f32, q.y as f32, q.z as f32, q.w as f32]
}

/// How a .glb is written.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GlbOptions {
    /// The bind (rest) pose of the skin and the joints' offsets.
    pub rest: Rest,
    /// Added to the root's height in every frame (mm): a root-zeroed motion
    /// lifted so that its feet stand on y = 0 ([`crate::skeletal::floor_lift_mm`]).
    pub lift_mm: f64,
}

/// The .glb bytes of `motion` (the H3.6M rest, as the data).
pub fn to_glb(motion: &SkeletalMotion) -> Vec<u8> {
    to_glb_with(motion, &GlbOptions::default())
}

/// The .glb bytes of `motion` written with `opts`.
pub fn to_glb_with(motion: &SkeletalMotion, opts: &GlbOptions) -> Vec<u8> {
    assert!(!motion.is_empty(), "an animation needs at least one frame");
    // Per joint, the rotation B[j] from the written rest frame to the skeleton's:
    // offset of j written as B[parent]⁻¹·offset, local rotation as
    // B[parent]⁻¹·R·B[j], so every world position is unchanged.
    let b_rest = rest_frames(opts.rest);
    let parent_frame = |j: usize| PARENTS[j].map_or(DQuat::IDENTITY, |p| b_rest[p]);
    let offset_of = |j: usize| parent_frame(j).inverse() * DVec3::from(OFFSETS_MM[j]);
    let rest = rest_positions();
    // The joints' rest positions in the written rest pose (every local rotation
    // the identity).
    let mut written_rest = [DVec3::ZERO; NUM_JOINTS];
    for j in 0..NUM_JOINTS {
        written_rest[j] = match PARENTS[j] {
            None => rest[j],
            Some(p) => written_rest[p] + offset_of(j),
        };
    }
    let lift = DVec3::new(0.0, opts.lift_mm, 0.0);
    let mut b = Builder {
        bin: Vec::new(),
        views: Vec::new(),
        accessors: Vec::new(),
    };
    // Mesh.
    let mesh = body_mesh();
    // Each vertex is bound to one joint: in the written rest it keeps its place
    // relative to that joint's frame, v' = rest'_j + B[j]⁻¹·(v − rest_j).
    let mut pos: Vec<f32> = Vec::with_capacity(mesh.positions.len() * 3);
    let mut nrm: Vec<f32> = Vec::with_capacity(mesh.normals.len() * 3);
    for ((p, n), &j) in mesh.positions.iter().zip(&mesh.normals).zip(&mesh.joints) {
        let j = j as usize;
        if b_rest[j] == DQuat::IDENTITY {
            // The skeleton's own rest: the mesh as it is.
            pos.extend(p);
            nrm.extend(n);
            continue;
        }
        let inv = b_rest[j].inverse();
        let v = DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        let rest_mm = rest[j] * METRES_PER_MM;
        let v = written_rest[j] * METRES_PER_MM + inv * (v - rest_mm);
        let n = inv * DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        pos.extend(v.as_vec3().to_array());
        nrm.extend(n.as_vec3().to_array());
    }
    let a_pos = b.floats(&pos, 3, "VEC3", Some(ARRAY_BUFFER), true);
    let a_nrm = b.floats(&nrm, 3, "VEC3", Some(ARRAY_BUFFER), false);
    let joints: Vec<u8> = mesh.joints.iter().flat_map(|&j| [j, 0, 0, 0]).collect();
    let a_jnt = b.raw(
        &joints,
        UNSIGNED_BYTE,
        mesh.joints.len(),
        "VEC4",
        ARRAY_BUFFER,
    );
    let weights: Vec<f32> = mesh
        .joints
        .iter()
        .flat_map(|_| [1.0f32, 0.0, 0.0, 0.0])
        .collect();
    let a_wgt = b.floats(&weights, 4, "VEC4", Some(ARRAY_BUFFER), false);
    let a_idx = if mesh.positions.len() < 65535 {
        let idx: Vec<u8> = mesh
            .indices
            .iter()
            .flat_map(|&i| (i as u16).to_le_bytes())
            .collect();
        b.raw(
            &idx,
            UNSIGNED_SHORT,
            mesh.indices.len(),
            "SCALAR",
            ELEMENT_ARRAY_BUFFER,
        )
    } else {
        let idx: Vec<u8> = mesh.indices.iter().flat_map(|&i| i.to_le_bytes()).collect();
        b.raw(
            &idx,
            UNSIGNED_INT,
            mesh.indices.len(),
            "SCALAR",
            ELEMENT_ARRAY_BUFFER,
        )
    };
    // Inverse bind matrices: the written rest pose has identity rotations, so
    // each is a translation by minus the joint's rest position (column-major 4×4).
    let mut ibm = Vec::with_capacity(NUM_JOINTS * 16);
    for p in written_rest.iter() {
        let t = -*p * METRES_PER_MM;
        ibm.extend([1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        ibm.extend([t.x as f32, t.y as f32, t.z as f32, 1.0]);
    }
    let a_ibm = b.floats(&ibm, 16, "MAT4", None, false);
    // Animation.
    let times: Vec<f32> = (0..motion.len())
        .map(|i| (i as f64 * motion.frame_time) as f32)
        .collect();
    let a_time = b.floats(&times, 1, "SCALAR", None, true);
    let mut samplers = Vec::new();
    let mut channels = Vec::new();
    let root_t: Vec<f32> = motion
        .frames
        .iter()
        .flat_map(|f| {
            ((f.root_translation + lift) * METRES_PER_MM)
                .as_vec3()
                .to_array()
        })
        .collect();
    let a_rt = b.floats(&root_t, 3, "VEC3", None, false);
    samplers.push(json!({"input": a_time, "output": a_rt, "interpolation": "LINEAR"}));
    channels.push(json!({"sampler": 0, "target": {"node": 0, "path": "translation"}}));
    for j in (0..NUM_JOINTS).filter(|&j| has_children(j)) {
        let mut prev = DQuat::IDENTITY;
        let mut q = Vec::with_capacity(motion.len() * 4);
        for f in &motion.frames {
            // Keep consecutive keys in the same hemisphere: viewers interpolate
            // component-wise / by slerp without taking the shorter way themselves.
            let mut r = (parent_frame(j).inverse() * f.rotations[j] * b_rest[j]).normalize();
            if r.dot(prev) < 0.0 {
                r = -r;
            }
            prev = r;
            q.extend(quat_f32(r));
        }
        let a = b.floats(&q, 4, "VEC4", None, false);
        samplers.push(json!({"input": a_time, "output": a, "interpolation": "LINEAR"}));
        channels.push(
            json!({"sampler": samplers.len() - 1, "target": {"node": j, "path": "rotation"}}),
        );
    }
    // Nodes: joints in their first frame's pose, then the body.
    let first = &motion.frames[0];
    let mut nodes = Vec::new();
    for j in 0..NUM_JOINTS {
        let t = if j == 0 {
            (first.root_translation + lift) * METRES_PER_MM
        } else {
            offset_of(j) * METRES_PER_MM
        };
        let mut n = json!({
            "name": JOINT_NAMES[j],
            "translation": t.as_vec3().to_array(),
            "rotation": quat_f32(parent_frame(j).inverse() * first.rotations[j] * b_rest[j]),
        });
        let kids = children(j);
        if !kids.is_empty() {
            n["children"] = json!(kids);
        }
        nodes.push(n);
    }
    nodes.push(json!({"name": "Body", "mesh": 0, "skin": 0}));
    let doc = json!({
        "asset": {"version": "2.0", "generator": concat!("neft export ", env!("CARGO_PKG_VERSION"))},
        "scene": 0,
        "scenes": [{"name": "H36M", "nodes": [0, NUM_JOINTS]}],
        "nodes": nodes,
        "meshes": [{"name": "Body", "primitives": [{
            "attributes": {"POSITION": a_pos, "NORMAL": a_nrm, "JOINTS_0": a_jnt, "WEIGHTS_0": a_wgt},
            "indices": a_idx,
            "material": 0,
            "mode": 4
        }]}],
        "materials": [{"name": "Body", "pbrMetallicRoughness": {
            "baseColorFactor": [0.8, 0.8, 0.8, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "skins": [{"name": "H36M", "inverseBindMatrices": a_ibm, "skeleton": 0,
                   "joints": (0..NUM_JOINTS).collect::<Vec<_>>()}],
        "animations": [{"name": "motion", "samplers": samplers, "channels": channels}],
        "accessors": b.accessors,
        "bufferViews": b.views,
        "buffers": [{"byteLength": b.bin.len().next_multiple_of(4)}],
    });
    glb_bytes(
        &serde_json::to_vec(&doc).expect("JSON of plain values"),
        b.bin,
    )
}

fn glb_bytes(json: &[u8], mut bin: Vec<u8>) -> Vec<u8> {
    let mut json = json.to_vec();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend(b"glTF");
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((json.len() as u32).to_le_bytes());
    out.extend(b"JSON");
    out.extend(json);
    out.extend((bin.len() as u32).to_le_bytes());
    out.extend(b"BIN\0");
    out.extend(bin);
    out
}

/// Write `motion` as .glb to `path` atomically.
pub fn write_glb(path: &Path, motion: &SkeletalMotion) -> std::io::Result<()> {
    write_glb_with(path, motion, &GlbOptions::default())
}

/// Write `motion` as .glb to `path` atomically, with `opts`.
pub fn write_glb_with(
    path: &Path,
    motion: &SkeletalMotion,
    opts: &GlbOptions,
) -> std::io::Result<()> {
    motion::atomic::write_file(path, &to_glb_with(motion, opts))
}

// ---------------------------------------------------------------------------
// Reading back (for checks and for tools that consume our files)

/// The JSON and binary chunks of a .glb.
pub fn read_glb_chunks(bytes: &[u8]) -> anyhow::Result<(Value, Vec<u8>)> {
    use anyhow::{bail, Context};
    let u32_at = |o: usize| -> anyhow::Result<u32> {
        let b = bytes.get(o..o + 4).context("truncated GLB")?;
        Ok(u32::from_le_bytes(b.try_into().expect("4 bytes")))
    };
    if bytes.get(0..4) != Some(b"glTF") {
        bail!("not a GLB file (magic is not \"glTF\")");
    }
    if u32_at(4)? != 2 {
        bail!("GLB version {} (expected 2)", u32_at(4)?);
    }
    let jlen = u32_at(12)? as usize;
    if bytes.get(16..20) != Some(b"JSON") {
        bail!("first GLB chunk is not JSON");
    }
    let json: Value =
        serde_json::from_slice(bytes.get(20..20 + jlen).context("truncated JSON chunk")?)?;
    let o = 20 + jlen;
    let bin = if o < bytes.len() {
        let blen = u32_at(o)? as usize;
        if bytes.get(o + 4..o + 8) != Some(b"BIN\0") {
            bail!("second GLB chunk is not BIN");
        }
        bytes
            .get(o + 8..o + 8 + blen)
            .context("truncated BIN chunk")?
            .to_vec()
    } else {
        Vec::new()
    };
    Ok((json, bin))
}

fn read_floats(doc: &Value, bin: &[u8], accessor: usize) -> anyhow::Result<(Vec<f32>, usize)> {
    use anyhow::{bail, Context};
    let a = &doc["accessors"][accessor];
    if a["componentType"].as_u64() != Some(FLOAT as u64) {
        bail!("accessor {accessor} is not FLOAT");
    }
    let n = match a["type"].as_str() {
        Some("SCALAR") => 1,
        Some("VEC3") => 3,
        Some("VEC4") => 4,
        t => bail!("accessor {accessor}: unsupported type {t:?}"),
    };
    let count = a["count"].as_u64().context("accessor count")? as usize;
    let v = &doc["bufferViews"][a["bufferView"].as_u64().context("bufferView")? as usize];
    let start = v["byteOffset"].as_u64().unwrap_or(0) as usize
        + a["byteOffset"].as_u64().unwrap_or(0) as usize;
    let stride = v["byteStride"]
        .as_u64()
        .map(|s| s as usize)
        .unwrap_or(4 * n);
    let mut out = Vec::with_capacity(count * n);
    for i in 0..count {
        for k in 0..n {
            let o = start + i * stride + 4 * k;
            let b = bin.get(o..o + 4).context("accessor outside the buffer")?;
            out.push(f32::from_le_bytes(b.try_into().expect("4 bytes")));
        }
    }
    Ok((out, n))
}

/// Joint world positions (mm, Y up) of every key frame of the first animation of
/// a .glb with our node naming, through glTF's own node hierarchy: nodes are
/// matched to joints by name, each node's translation / rotation is its animated
/// value at the key (keys must be shared by all channels) or its static one.
/// Returns the key spacing (seconds) and the poses.
pub fn read_glb_positions(path: &Path) -> anyhow::Result<(f64, Vec<Pose>)> {
    use anyhow::{bail, Context};
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let (doc, bin) = read_glb_chunks(&bytes).with_context(|| path.display().to_string())?;
    let nodes = doc["nodes"].as_array().context("no nodes")?;
    let mut node_of = [usize::MAX; NUM_JOINTS];
    for (i, n) in nodes.iter().enumerate() {
        if let Some(j) = n["name"].as_str().and_then(motion::skeleton::joint_index) {
            node_of[j] = i;
        }
    }
    if let Some(j) = node_of.iter().position(|&n| n == usize::MAX) {
        bail!("{}: no node named {:?}", path.display(), JOINT_NAMES[j]);
    }
    let vec_of = |v: &Value, d: &[f64]| -> Vec<f64> {
        v.as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_else(|| d.to_vec())
    };
    let mut trans: Vec<Vec<DVec3>> = Vec::new();
    let mut rots: Vec<Vec<DQuat>> = Vec::new();
    for j in 0..NUM_JOINTS {
        let n = &nodes[node_of[j]];
        let t = vec_of(&n["translation"], &[0.0; 3]);
        let r = vec_of(&n["rotation"], &[0.0, 0.0, 0.0, 1.0]);
        trans.push(vec![DVec3::new(t[0], t[1], t[2])]);
        rots.push(vec![DQuat::from_xyzw(r[0], r[1], r[2], r[3])]);
    }
    let anim = &doc["animations"][0];
    let mut times: Option<Vec<f32>> = None;
    for ch in anim["channels"]
        .as_array()
        .context("no animation channels")?
    {
        let node = ch["target"]["node"].as_u64().context("channel node")? as usize;
        let Some(j) = node_of.iter().position(|&n| n == node) else {
            continue;
        };
        let s = &anim["samplers"][ch["sampler"].as_u64().context("sampler")? as usize];
        let (input, _) = read_floats(&doc, &bin, s["input"].as_u64().context("input")? as usize)?;
        let (out, n) = read_floats(&doc, &bin, s["output"].as_u64().context("output")? as usize)?;
        match &times {
            None => times = Some(input),
            Some(t) if *t != input => {
                bail!("{}: channels with different key times", path.display())
            }
            _ => {}
        }
        match (ch["target"]["path"].as_str(), n) {
            (Some("translation"), 3) => {
                trans[j] = out
                    .chunks(3)
                    .map(|c| DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64))
                    .collect()
            }
            (Some("rotation"), 4) => {
                rots[j] = out
                    .chunks(4)
                    .map(|c| {
                        DQuat::from_xyzw(c[0] as f64, c[1] as f64, c[2] as f64, c[3] as f64)
                            .normalize()
                    })
                    .collect()
            }
            _ => {}
        }
    }
    let times = times.unwrap_or_else(|| vec![0.0]);
    let dt = if times.len() > 1 {
        (times[times.len() - 1] - times[0]) as f64 / (times.len() - 1) as f64
    } else {
        0.0
    };
    let at = |v: &Vec<DVec3>, i: usize| if v.len() == 1 { v[0] } else { v[i] };
    let atq = |v: &Vec<DQuat>, i: usize| if v.len() == 1 { v[0] } else { v[i] };
    let poses = (0..times.len())
        .map(|i| {
            let mut rot = [DQuat::IDENTITY; NUM_JOINTS];
            let mut pos = [DVec3::ZERO; NUM_JOINTS];
            for j in 0..NUM_JOINTS {
                let (t, r) = (at(&trans[j], i), atq(&rots[j], i));
                match PARENTS[j] {
                    None => {
                        rot[j] = r;
                        pos[j] = t;
                    }
                    Some(p) => {
                        rot[j] = rot[p] * r;
                        pos[j] = pos[p] + rot[p] * t;
                    }
                }
            }
            pos.map(|p| p / METRES_PER_MM)
        })
        .collect();
    Ok((dt, poses))
}
