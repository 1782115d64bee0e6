//! Export of ground truth and predictions: BVH, glTF binary, depth rendering,
//! ControlNet depth-conditioning sheets and ComfyUI workflows.
