//! Workflow templates in ComfyUI's API format with `{{name}}` placeholders, and
//! their filling.

use super::workflow::validate_workflow;
use anyhow::{bail, Context};
use serde_json::{Map, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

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
    scan_placeholders(s).0
}

/// Every `{{name}}` in `s` with its byte offset, and the offset of a `{{` that no
/// `}}` closes, if any (the scan stops there).
fn scan_placeholders(s: &str) -> (Vec<(usize, &str)>, Option<usize>) {
    let mut out = Vec::new();
    let mut rest = 0;
    while let Some(a) = s[rest..].find("{{") {
        let start = rest + a;
        let Some(b) = s[start + 2..].find("}}") else {
            return (out, Some(start));
        };
        out.push((start, s[start + 2..start + 2 + b].trim()));
        rest = start + 2 + b + 2;
    }
    (out, None)
}

impl Template {
    pub fn load(path: &Path) -> anyhow::Result<Template> {
        let bytes =
            super::read_small_file(path, super::MAX_WORKFLOW_BYTES, "the workflow template")?;
        let text = String::from_utf8(bytes).with_context(|| {
            format!(
                "{}: the workflow template is not UTF-8 text",
                path.display()
            )
        })?;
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
        let mut used = BTreeSet::new();
        // Placeholders that are the whole value of a node's input, and where each
        // placeholder sits inside a longer string.
        let mut whole = BTreeSet::new();
        let mut inside = BTreeMap::new();
        let mut unclosed = None;
        walk_strings(&self.value, &mut Vec::new(), &mut |path, s| {
            let (found, open) = scan_placeholders(s);
            if let Some(name) = whole_placeholder(s) {
                if path.len() == 3 && path[1] == "inputs" {
                    whole.insert(name.to_string());
                }
            }
            for (_, name) in &found {
                inside
                    .entry(name.to_string())
                    .or_insert_with(|| path.join("."));
                used.insert(name.to_string());
                if !PLACEHOLDERS.contains(name) {
                    bad.push((path.join("."), name.to_string()));
                }
            }
            if let (None, Some(open)) = (&unclosed, open) {
                let frag: String = s[open..]
                    .chars()
                    .take_while(|c| *c != '"' && *c != '\\')
                    .take(20)
                    .collect();
                unclosed = Some((path.join("."), frag));
            }
        });
        if let Some((at, frag)) = unclosed {
            bail!(
                "{}:{}: `{{{{` without `}}}}` in {at} ({frag:?}): a placeholder is written {{{{name}}}}",
                self.path.display(),
                self.line_of(&frag)
            );
        }
        // The sheet is what the workflow conditions on, and each seed one job.
        for needed in ["sheet", "seed"] {
            anyhow::ensure!(
                used.contains(needed),
                "{}: the workflow has no {{{{{needed}}}}} placeholder ({})",
                self.path.display(),
                if needed == "sheet" {
                    "the depth sheet would not reach the ControlNet"
                } else {
                    "every seed would make the same image"
                }
            );
            // The seed and the sheet name replace a node's input value at every
            // prompt, so each must be one input's whole value, not text in a string.
            anyhow::ensure!(
                whole.contains(needed),
                "{}:{}: {{{{{needed}}}}} appears only inside a longer string (in {}); it must be the whole \
                 value of a node input, e.g. \"{}\": \"{{{{{needed}}}}}\", so that {}",
                self.path.display(),
                self.line_of(&format!("{{{{{needed}")),
                inside.get(needed).map(String::as_str).unwrap_or("?"),
                if needed == "sheet" { "image" } else { "seed" },
                if needed == "sheet" {
                    "each prompt loads its own uploaded sheet"
                } else {
                    "each prompt gets its own seed"
                }
            );
        }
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

/// The placeholder `s` consists of, if it is exactly one (`"{{seed}}"`).
fn whole_placeholder(s: &str) -> Option<&str> {
    let found = placeholders_in(s);
    let t = s.trim();
    (found.len() == 1 && t.starts_with("{{") && t.ends_with("}}")).then(|| found[0].1)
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
            if let Some(name) = whole_placeholder(s) {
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
            // One pass over the template's own text: a value is written once and
            // never read again as placeholders (`--positive 'walk {{negative}}'`
            // stays as given).
            let mut out = String::with_capacity(s.len());
            let mut rest = 0;
            for (start, name) in found {
                out.push_str(&s[rest..start]);
                let end = start + 2 + s[start + 2..].find("}}").expect("scanned") + 2;
                match values.get(name) {
                    Some(Value::String(t)) => out.push_str(t),
                    Some(other) => out.push_str(&other.to_string()),
                    None => {
                        missing.insert(name.to_string());
                        out.push_str(&s[start..end]);
                    }
                }
                rest = end;
            }
            out.push_str(&s[rest..]);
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

    fn template(text: &str) -> Template {
        Template {
            path: PathBuf::from("t.json"),
            text: text.to_string(),
            value: serde_json::from_str(text).unwrap(),
        }
    }

    #[test]
    fn a_template_needs_the_sheet_and_the_seed_and_closed_placeholders() {
        let ok = r#"{"1": {"inputs": {"image": "{{sheet}}", "seed": "{{seed}}"}}}"#;
        template(ok).check_placeholders().unwrap();
        for (text, want) in [
            (
                r#"{"1": {"inputs": {"seed": "{{seed}}"}}}"#,
                "no {{sheet}} placeholder",
            ),
            (
                r#"{"1": {"inputs": {"image": "{{sheet}}"}}}"#,
                "no {{seed}} placeholder",
            ),
            (
                "{\"1\": {\"inputs\": {\"image\": \"{{sheet}}\",\n \"seed\": \"{{seed\"}}}",
                "t.json:2: `{{` without `}}` in 1.inputs.seed",
            ),
            (
                r#"{"1": {"inputs": {"image": "{{sheet}} and {{ more", "seed": "{{seed}}"}}}"#,
                "`{{` without `}}` in 1.inputs.image",
            ),
        ] {
            let e = template(text).check_placeholders().unwrap_err().to_string();
            assert!(e.contains(want), "{text}: {e}");
        }
    }
}
