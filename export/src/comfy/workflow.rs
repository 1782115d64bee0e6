//! ComfyUI's API format and its structural check: a JSON object mapping node ids
//! to `{"class_type": …, "inputs": {…}}`; an input is either a literal or a link
//! `[node_id, output_slot]`.

use anyhow::{bail, Context};
use serde_json::Value;

/// Output types of the node types we know, and their required link inputs with
/// the type each expects; literal inputs are listed with `None`.
const NODE_TYPES: &[(&str, &[&str], Inputs)] = &[
    (
        "CheckpointLoaderSimple",
        &["MODEL", "CLIP", "VAE"],
        &[("ckpt_name", None)],
    ),
    (
        "ControlNetLoader",
        &["CONTROL_NET"],
        &[("control_net_name", None)],
    ),
    ("LoadImage", &["IMAGE", "MASK"], &[("image", None)]),
    (
        "CLIPTextEncode",
        &["CONDITIONING"],
        &[("text", None), ("clip", Some("CLIP"))],
    ),
    (
        "ControlNetApplyAdvanced",
        &["CONDITIONING", "CONDITIONING"],
        &[
            ("positive", Some("CONDITIONING")),
            ("negative", Some("CONDITIONING")),
            ("control_net", Some("CONTROL_NET")),
            ("image", Some("IMAGE")),
            ("strength", None),
            ("start_percent", None),
            ("end_percent", None),
        ],
    ),
    (
        "EmptyLatentImage",
        &["LATENT"],
        &[("width", None), ("height", None), ("batch_size", None)],
    ),
    (
        "KSampler",
        &["LATENT"],
        &[
            ("model", Some("MODEL")),
            ("seed", None),
            ("steps", None),
            ("cfg", None),
            ("sampler_name", None),
            ("scheduler", None),
            ("positive", Some("CONDITIONING")),
            ("negative", Some("CONDITIONING")),
            ("latent_image", Some("LATENT")),
            ("denoise", None),
        ],
    ),
    (
        "VAEDecode",
        &["IMAGE"],
        &[("samples", Some("LATENT")), ("vae", Some("VAE"))],
    ),
    (
        "SaveImage",
        &[],
        &[("images", Some("IMAGE")), ("filename_prefix", None)],
    ),
];

/// Optional link inputs (name, expected type) of known node types.
const OPTIONAL_LINKS: &[(&str, &str, &str)] = &[("ControlNetApplyAdvanced", "vae", "VAE")];

/// Inputs of a node type: (name, expected link type or `None` for a literal).
type Inputs = &'static [(&'static str, Option<&'static str>)];

fn node_type(class: &str) -> Option<(&'static [&'static str], Inputs)> {
    NODE_TYPES
        .iter()
        .find(|(c, _, _)| *c == class)
        .map(|(_, o, i)| (*o, *i))
}

/// The output types of a known node type.
pub fn output_types(class: &str) -> Option<&'static [&'static str]> {
    node_type(class).map(|(o, _)| o)
}

/// A link input `[node_id, slot]`.
fn as_link(v: &Value) -> Option<(&str, u64)> {
    let a = v.as_array()?;
    if a.len() != 2 {
        return None;
    }
    Some((a[0].as_str()?, a[1].as_u64()?))
}

/// Check the structure of an API-format workflow: every node has a known
/// `class_type` and its required inputs; every link names an existing node and
/// an output slot that node's type has, of the type the input expects.
pub fn validate_workflow(wf: &Value) -> anyhow::Result<()> {
    let nodes = wf
        .as_object()
        .context("a workflow in API format is a JSON object of nodes")?;
    anyhow::ensure!(!nodes.is_empty(), "the workflow has no nodes");
    for (id, node) in nodes {
        let class = node
            .get("class_type")
            .and_then(Value::as_str)
            .with_context(|| format!("node {id}: no class_type"))?;
        let inputs = node
            .get("inputs")
            .and_then(Value::as_object)
            .with_context(|| format!("node {id} ({class}): no inputs object"))?;
        let Some((_, required)) = node_type(class) else {
            let known: Vec<&str> = NODE_TYPES.iter().map(|t| t.0).collect();
            bail!(
                "node {id}: unknown node type {class:?} (known: {})",
                known.join(", ")
            );
        };
        for (name, _) in required {
            anyhow::ensure!(
                inputs.contains_key(*name),
                "node {id} ({class}): required input {name:?} is missing"
            );
        }
        for (name, value) in inputs {
            let expected = required
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, t)| *t)
                .or_else(|| {
                    OPTIONAL_LINKS
                        .iter()
                        .find(|(c, n, _)| *c == class && n == name)
                        .map(|(_, _, t)| Some(*t))
                });
            let Some(expected) = expected else {
                bail!("node {id} ({class}): unknown input {name:?}");
            };
            match (as_link(value), expected) {
                (Some((src, slot)), Some(want)) => {
                    let src_node = nodes.get(src).with_context(|| {
                        format!("node {id} ({class}) input {name:?} links to node {src:?}, which does not exist")
                    })?;
                    let src_class = src_node
                        .get("class_type")
                        .and_then(Value::as_str)
                        .with_context(|| format!("node {src}: no class_type"))?;
                    let outs = output_types(src_class)
                        .with_context(|| format!("node {src}: unknown node type {src_class:?}"))?;
                    let Some(got) = outs.get(slot as usize) else {
                        bail!(
                            "node {id} ({class}) input {name:?} links to output {slot} of node {src} \
                             ({src_class}), which has {} output(s)",
                            outs.len()
                        );
                    };
                    anyhow::ensure!(
                        *got == want,
                        "node {id} ({class}) input {name:?} expects {want} but output {slot} of node {src} \
                         ({src_class}) is {got}"
                    );
                }
                (None, Some(want)) => {
                    bail!("node {id} ({class}) input {name:?} must be a link [node_id, slot] to a {want} output")
                }
                (Some(_), None) => {
                    bail!("node {id} ({class}) input {name:?} takes a value, not a link")
                }
                (None, None) => {}
            }
        }
    }
    Ok(())
}

/// Set `input` of `node` in a workflow (used to vary the seed and the image name).
pub fn set_input(wf: &mut Value, node: &str, input: &str, value: Value) -> anyhow::Result<()> {
    let slot = wf
        .get_mut(node)
        .and_then(|n| n.get_mut("inputs"))
        .and_then(|i| i.as_object_mut())
        .with_context(|| format!("the workflow has no node {node:?} with inputs"))?;
    slot.insert(input.to_string(), value);
    Ok(())
}
