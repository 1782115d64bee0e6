//! ComfyUI workflows: templates in ComfyUI's API format with `{{name}}`
//! placeholders, their filling and structural check. The client that talks to a
//! ComfyUI server is in [`client`].
//!
//! API format: a JSON object mapping node ids to `{"class_type": …, "inputs": {…}}`;
//! an input is either a literal or a link `[node_id, output_slot]`.

use anyhow::{bail, Context};
use serde_json::{Map, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

pub mod client;
pub use client::{Client, ClientOptions};

/// The placeholders a template may use.
pub const PLACEHOLDERS: [&str; 14] = [
    "sheet",
    "seed",
    "width",
    "height",
    "positive",
    "negative",
    "checkpoint",
    "controlnet",
    "strength",
    "steps",
    "cfg",
    "sampler",
    "scheduler",
    "prefix",
];

/// The minimal prompt of the paper's sheets.
pub const POSITIVE_PROMPT: &str = "person walking forward, side view, consistent lighting";
pub const NEGATIVE_PROMPT: &str =
    "blurry, deformed, extra limbs, missing limbs, duplicate, text, watermark, inconsistent lighting";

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

/// A workflow template read from a file.
#[derive(Clone, Debug)]
pub struct Template {
    pub path: PathBuf,
    pub text: String,
    pub value: Value,
}

/// Where a placeholder that is a whole input value was substituted.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Substitution {
    pub placeholder: String,
    pub node: String,
    pub input: String,
}

/// A filled workflow.
#[derive(Clone, Debug)]
pub struct Filled {
    pub workflow: Value,
    pub substitutions: Vec<Substitution>,
}

impl Filled {
    /// The (node, input) pairs that received `placeholder` as their whole value.
    pub fn inputs_of(&self, placeholder: &str) -> Vec<(String, String)> {
        self.substitutions
            .iter()
            .filter(|s| s.placeholder == placeholder)
            .map(|s| (s.node.clone(), s.input.clone()))
            .collect()
    }
}

/// Every `{{name}}` in `s`, with its byte offset.
fn placeholders_in(s: &str) -> Vec<(usize, &str)> {
    let mut out = Vec::new();
    let mut rest = 0;
    while let Some(a) = s[rest..].find("{{") {
        let start = rest + a;
        let Some(b) = s[start + 2..].find("}}") else {
            break;
        };
        out.push((start, s[start + 2..start + 2 + b].trim()));
        rest = start + 2 + b + 2;
    }
    out
}

impl Template {
    pub fn load(path: &Path) -> anyhow::Result<Template> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the workflow template", path.display()))?;
        let value: Value = serde_json::from_str(&text).map_err(|e| {
            anyhow::anyhow!(
                "{}:{}:{}: not valid JSON: {e}",
                path.display(),
                e.line(),
                e.column()
            )
        })?;
        let t = Template {
            path: path.to_path_buf(),
            text,
            value,
        };
        t.check_placeholders()?;
        Ok(t)
    }

    /// 1-based line of the first occurrence of `needle` in the template text.
    fn line_of(&self, needle: &str) -> usize {
        self.text
            .find(needle)
            .map(|i| self.text[..i].matches('\n').count() + 1)
            .unwrap_or(0)
    }

    /// Unknown placeholders are errors naming the file, line, node and input.
    pub fn check_placeholders(&self) -> anyhow::Result<()> {
        let mut bad = Vec::new();
        walk_strings(&self.value, &mut Vec::new(), &mut |path, s| {
            for (_, name) in placeholders_in(s) {
                if !PLACEHOLDERS.contains(&name) {
                    bad.push((path.join("."), name.to_string()));
                }
            }
        });
        if let Some((at, name)) = bad.first() {
            bail!(
                "{}:{}: unknown placeholder {{{{{name}}}}} in {at} (known: {})",
                self.path.display(),
                self.line_of(&format!("{{{{{name}")),
                PLACEHOLDERS.join(", ")
            );
        }
        Ok(())
    }

    /// Substitute `values`. A string that is exactly one placeholder takes the
    /// value as is (numbers stay numbers); placeholders inside longer strings are
    /// replaced by the value's text. The result must pass [`validate_workflow`].
    pub fn fill(&self, values: &BTreeMap<String, Value>) -> anyhow::Result<Filled> {
        self.check_placeholders()?;
        let mut subs = Vec::new();
        let mut missing = BTreeSet::new();
        let wf = fill_value(
            &self.value,
            values,
            &mut Vec::new(),
            &mut subs,
            &mut missing,
        );
        if let Some(m) = missing.first() {
            bail!(
                "{}:{}: no value for placeholder {{{{{m}}}}}",
                self.path.display(),
                self.line_of(&format!("{{{{{m}"))
            );
        }
        validate_workflow(&wf)
            .with_context(|| format!("{}: invalid workflow", self.path.display()))?;
        Ok(Filled {
            workflow: wf,
            substitutions: subs,
        })
    }
}

fn walk_strings(v: &Value, path: &mut Vec<String>, f: &mut impl FnMut(&[String], &str)) {
    match v {
        Value::String(s) => f(path, s),
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                path.push(i.to_string());
                walk_strings(x, path, f);
                path.pop();
            }
        }
        Value::Object(o) => {
            for (k, x) in o {
                path.push(k.clone());
                walk_strings(x, path, f);
                path.pop();
            }
        }
        _ => {}
    }
}

fn fill_value(
    v: &Value,
    values: &BTreeMap<String, Value>,
    path: &mut Vec<String>,
    subs: &mut Vec<Substitution>,
    missing: &mut BTreeSet<String>,
) -> Value {
    match v {
        Value::String(s) => {
            let found = placeholders_in(s);
            if found.is_empty() {
                return v.clone();
            }
            let whole = found.len() == 1 && s.trim().starts_with("{{") && s.trim().ends_with("}}");
            if whole {
                let name = found[0].1;
                let Some(val) = values.get(name) else {
                    missing.insert(name.to_string());
                    return v.clone();
                };
                // Path: [node, "inputs", input]
                if path.len() == 3 && path[1] == "inputs" {
                    subs.push(Substitution {
                        placeholder: name.to_string(),
                        node: path[0].clone(),
                        input: path[2].clone(),
                    });
                }
                return val.clone();
            }
            let mut out = s.clone();
            for (_, name) in found {
                match values.get(name) {
                    Some(Value::String(t)) => out = out.replace(&format!("{{{{{name}}}}}"), t),
                    Some(other) => {
                        out = out.replace(&format!("{{{{{name}}}}}"), &other.to_string())
                    }
                    None => {
                        missing.insert(name.to_string());
                    }
                }
            }
            Value::String(out)
        }
        Value::Array(a) => Value::Array(
            a.iter()
                .enumerate()
                .map(|(i, x)| {
                    path.push(i.to_string());
                    let r = fill_value(x, values, path, subs, missing);
                    path.pop();
                    r
                })
                .collect(),
        ),
        Value::Object(o) => {
            let mut m = Map::new();
            for (k, x) in o {
                path.push(k.clone());
                m.insert(k.clone(), fill_value(x, values, path, subs, missing));
                path.pop();
            }
            Value::Object(m)
        }
        _ => v.clone(),
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_placeholders() {
        let p = placeholders_in("a {{seed}} b {{ width }}");
        assert_eq!(
            p.iter().map(|x| x.1).collect::<Vec<_>>(),
            vec!["seed", "width"]
        );
    }
}
