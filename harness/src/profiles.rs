//! Policy sizes per experiment profile, from `configs/policies/<policy>.toml`.
//!
//! A profile's table overrides the paper configuration key by key, so the file only lists what
//! differs, and a misspelt key is caught instead of silently keeping the paper's value.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use policies::zoo::PolicyConfig;
use serde_json::Value;

use crate::checkout;

pub const PROFILES: [&str; 3] = ["paper", "quick", "smoke"];

/// Whether `merge` takes keys the base does not have.
#[derive(Clone, Copy, PartialEq)]
pub enum NewKeys {
    /// A full configuration: a key it lacks is misspelt.
    Refuse,
    /// A file another extends: it lists only what it sets.
    Add,
}

/// Recursively applies `over` onto `base`. Tagged enums (tables with a "kind") are replaced
/// whole, since their fields depend on the kind.
pub fn merge(base: &mut Value, over: &Value, path: &str, new_keys: NewKeys) -> Result<()> {
    let (Value::Object(b), Value::Object(o)) = (&mut *base, over) else {
        *base = over.clone();
        return Ok(());
    };
    if o.contains_key("kind") {
        *base = over.clone();
        return Ok(());
    }
    for (key, value) in o {
        let here = if path.is_empty() { key.clone() } else { format!("{path}.{key}") };
        match b.get_mut(key) {
            Some(slot) => merge(slot, value, &here, new_keys)?,
            None if new_keys == NewKeys::Add => {
                b.insert(key.clone(), value.clone());
            }
            None => bail!(
                "unknown key '{here}' (known: {})",
                b.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        }
    }
    Ok(())
}

/// Policy `policy`'s configuration for `profile`: `configs/policies/<policy>.toml`'s table
/// over the policy's paper configuration.
pub fn policy_config(policy: &str, profile: &str) -> Result<PolicyConfig> {
    let paper = PolicyConfig::paper(policy)?;
    let (path, text) = policy_file(policy)?;
    config_from(paper, &text, &path, profile)
}

/// The key of a profile's table in `configs/policies/<policy>.toml` that holds the policy's own
/// training recipe (`[paper.train]`: keys of an experiment's `[train]`), apart from its model keys.
const TRAIN_KEY: &str = "train";

/// The policy's own training recipe for `profile`, as JSON keys of `[train]`, if its file has one.
pub fn policy_train(policy: &str, profile: &str) -> Result<Option<(PathBuf, Value)>> {
    PolicyConfig::paper(policy)?;
    let (path, text) = policy_file(policy)?;
    let file: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let Some(train) = file.get(profile).and_then(|t| t.get(TRAIN_KEY)) else { return Ok(None) };
    Ok(Some((path, serde_json::to_value(train)?)))
}

fn policy_file(policy: &str) -> Result<(PathBuf, String)> {
    let path = checkout::configs()?.join(format!("policies/{policy}.toml"));
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    Ok((path, text))
}

/// `cfg` with `over` (a JSON object of keys to change, such as `{"sampler": {"spacing":
/// "trailing"}}`) applied key by key, refusing keys the configuration does not have.
pub fn overlay(cfg: &PolicyConfig, over: &Value) -> Result<PolicyConfig> {
    let mut json = cfg.config_json();
    merge(&mut json, over, "", NewKeys::Refuse)?;
    PolicyConfig::from_json(cfg.name(), json).context("invalid value")
}

fn config_from(
    paper: PolicyConfig,
    text: &str,
    path: &Path,
    profile: &str,
) -> Result<PolicyConfig> {
    let file: toml::Table =
        toml::from_str(text).with_context(|| format!("parsing {}", path.display()))?;
    let Some(table) = file.get(profile) else {
        bail!(
            "{}: no [{profile}] table (profiles: {})",
            path.display(),
            file.keys().cloned().collect::<Vec<_>>().join(", ")
        );
    };
    let mut cfg = paper.config_json();
    let mut over = serde_json::to_value(table)?;
    if let Some(o) = over.as_object_mut() {
        o.remove(TRAIN_KEY);
    }
    merge(&mut cfg, &over, "", NewKeys::Refuse)
        .with_context(|| format!("{} [{profile}]", path.display()))?;
    PolicyConfig::from_json(paper.name(), cfg)
        .with_context(|| format!("{} [{profile}]: invalid value", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_profile_resolves() {
        for policy in policies::zoo::POLICIES {
            for p in PROFILES {
                policy_config(policy, p).unwrap();
            }
            assert_eq!(
                policy_config(policy, "paper").unwrap(),
                PolicyConfig::paper(policy).unwrap()
            );
        }
        let PolicyConfig::Tenma(quick) = policy_config("tenma", "quick").unwrap() else {
            panic!("tenma's config")
        };
        assert_eq!(quick.dim, 64);
    }

    #[test]
    fn a_misspelt_key_names_the_file_and_key() {
        let paper = PolicyConfig::paper("tenma").unwrap();
        let err =
            config_from(paper, "[quick]\ndimm = 3\n", Path::new("x.toml"), "quick").unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("x.toml") && msg.contains("dimm"), "{msg}");
        let err = config_from(paper, "[quick]\ndim = \"big\"\n", Path::new("x.toml"), "quick")
            .unwrap_err();
        assert!(format!("{err:#}").contains("x.toml [quick]"), "{err:#}");
        assert!(config_from(paper, "[quick]\n", Path::new("x.toml"), "huge").is_err());
    }

    #[test]
    fn an_overlay_changes_only_its_keys_and_refuses_unknown_ones() {
        let paper = PolicyConfig::paper("tenma").unwrap();
        let over = serde_json::json!({ "sampler": { "spacing": "trailing" } });
        let PolicyConfig::Tenma(got) = overlay(&paper, &over).unwrap() else {
            panic!("tenma's config")
        };
        let PolicyConfig::Tenma(want) = paper else { panic!("tenma's config") };
        assert_eq!(got.sampler.spacing, policies::diffusion::Spacing::Trailing);
        let mut back = got;
        back.sampler.spacing = want.sampler.spacing;
        assert_eq!(back, want, "only the spacing changes");
        let err = overlay(&paper, &serde_json::json!({ "sampler": { "spacin": "trailing" } }))
            .unwrap_err();
        assert!(format!("{err:#}").contains("sampler.spacin"), "{err:#}");
        assert!(
            overlay(&paper, &serde_json::json!({ "sampler": { "spacing": "sideways" } })).is_err()
        );
    }
}
