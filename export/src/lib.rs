//! Export of ground truth and predictions: BVH, glTF binary, depth rendering,
//! ControlNet depth-conditioning sheets and ComfyUI workflows.

pub mod blender;
pub mod body;
pub mod bvh;
pub mod bvh_reader;
pub mod check;
pub mod comfy;
pub mod gltf;
pub mod ik;
mod mesh;
pub mod render;
pub mod rig;
pub mod scene;
pub mod sequence;
pub mod sheets;
pub mod skeletal;
