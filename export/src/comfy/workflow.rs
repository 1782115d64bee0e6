//! ComfyUI's API format and its checks: a JSON object mapping node ids to
//! `{"class_type": …, "inputs": {…}}`; an input is either a literal or a link
//! `[node_id, output_slot]`.
//!
//! Any node type may appear (a user's own upscaler, IPAdapter or custom node):
//! offline only the structure is checked ([`validate_workflow`]); the node types,
//! their required inputs and the types of links are checked against a server's
//! own `/object_info` before a prompt goes there ([`check_against_server`]).

use anyhow::{bail, Context};
use serde_json::Value;

/// The most nodes a workflow may have (ComfyUI's largest shared workflows have a
/// few hundred).
pub const MAX_NODES: usize = 10_000;

/// A link input `[node_id, slot]`.
pub fn as_link(v: &Value) -> Option<(&str, u64)> {
    let a = v.as_array()?;
    if a.len() != 2 {
        return None;
    }
    Some((a[0].as_str()?, a[1].as_u64()?))
}

/// Check the structure of an API-format workflow: every node has a `class_type`
/// and an `inputs` object, and every link names an existing node. Node types are
/// not judged here: a server says which it has.
pub fn validate_workflow(wf: &Value) -> anyhow::Result<()> {
    let nodes = wf
        .as_object()
        .context("a workflow in API format is a JSON object of nodes")?;
    anyhow::ensure!(!nodes.is_empty(), "the workflow has no nodes");
    anyhow::ensure!(
        nodes.len() <= MAX_NODES,
        "the workflow has {} nodes, more than the {MAX_NODES} accepted",
        nodes.len()
    );
    for (id, node) in nodes {
        let class = node
            .get("class_type")
            .and_then(Value::as_str)
            .filter(|c| !c.trim().is_empty())
            .with_context(|| format!("node {id}: no class_type"))?;
        let inputs = node
            .get("inputs")
            .and_then(Value::as_object)
            .with_context(|| format!("node {id} ({class}): no inputs object"))?;
        for (name, value) in inputs {
            if let Some((src, _)) = as_link(value) {
                anyhow::ensure!(
                    nodes.contains_key(src),
                    "node {id} ({class}) input {name:?} links to node {src:?}, which does not exist"
                );
            }
        }
    }
    Ok(())
}

/// The declared type of an input in `/object_info`: `["MODEL", {…}]` → `MODEL`;
/// a list of choices (a combo) → `COMBO`.
fn input_type(spec: &Value) -> Option<&str> {
    match spec.get(0)? {
        Value::String(s) => Some(s),
        Value::Array(_) => Some("COMBO"),
        _ => None,
    }
}

/// Whether an output of type `got` may feed an input of type `want` (`*` takes
/// anything; a type may list alternatives, `IMAGE,MASK`).
fn fits(got: &str, want: &str) -> bool {
    got == "*"
        || want == "*"
        || want
            .split(',')
            .any(|w| got.split(',').any(|g| g.trim() == w.trim()))
}

/// Check a workflow against a server's `/object_info` (the reply of `GET
/// /object_info`): every node type exists there, every required input is given,
/// every link names an output slot its source node has, of a type the input takes.
/// Errors name the node, its type and the input.
pub fn check_against_server(wf: &Value, info: &Value) -> anyhow::Result<()> {
    validate_workflow(wf)?;
    let nodes = wf.as_object().expect("checked above");
    let mut missing: Vec<String> = Vec::new();
    for node in nodes.values() {
        let class = node["class_type"].as_str().expect("checked above");
        if info.get(class).is_none() && !missing.iter().any(|m| m == class) {
            missing.push(class.to_string());
        }
    }
    if !missing.is_empty() {
        bail!(
            "the server has no node type {} (install the custom node, or use another server)",
            missing
                .iter()
                .map(|m| format!("{m:?}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    for (id, node) in nodes {
        let class = node["class_type"].as_str().expect("checked above");
        let spec = &info[class];
        let inputs = node["inputs"].as_object().expect("checked above");
        if let Some(required) = spec.pointer("/input/required").and_then(Value::as_object) {
            for name in required.keys() {
                anyhow::ensure!(
                    inputs.contains_key(name),
                    "node {id} ({class}): required input {name:?} is missing"
                );
            }
        }
        for (name, value) in inputs {
            let Some((src, slot)) = as_link(value) else {
                continue;
            };
            let src_class = nodes[src]["class_type"].as_str().expect("checked above");
            let outs = info[src_class]
                .get("output")
                .and_then(Value::as_array)
                .map(Vec::as_slice)
                .unwrap_or(&[]);
            let Some(got) = usize::try_from(slot).ok().and_then(|s| outs.get(s)) else {
                bail!(
                    "node {id} ({class}) input {name:?} links to output {slot} of node {src} \
                     ({src_class}), which has {} output(s)",
                    outs.len()
                );
            };
            let want = ["required", "optional"]
                .iter()
                .find_map(|k| spec.pointer(&format!("/input/{k}/{}", pointer_escape(name))))
                .and_then(input_type);
            if let (Some(got), Some(want)) = (got.as_str(), want) {
                anyhow::ensure!(
                    fits(got, want),
                    "node {id} ({class}) input {name:?} expects {want} but output {slot} of node {src} \
                     ({src_class}) is {got}"
                );
            }
        }
    }
    Ok(())
}

/// A JSON pointer token for `name` (RFC 6901).
fn pointer_escape(name: &str) -> String {
    name.replace('~', "~0").replace('/', "~1")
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
