//! Policy sizes per experiment profile, from `configs/policies/<policy>.toml`.
//!
//! A profile's table overrides the paper configuration key by key, so the file only lists what
//! differs, and a misspelt key is caught instead of silently keeping the paper's value.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use policies::tenma::TenmaConfig;
use serde_json::Value;

pub const PROFILES: [&str; 3] = ["paper", "quick", "smoke"];

/// `configs/` of the workspace this binary was built from.
pub fn configs_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

/// Recursively applies `over` onto `base`, refusing keys `base` does not have. Tagged enums
/// (tables with a "kind") are replaced whole, since their fields depend on the kind.
fn merge(base: &mut Value, over: &Value, path: &str) -> Result<()> {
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
            Some(slot) => merge(slot, value, &here)?,
            None => bail!("unknown key '{here}' (known: {})", b.keys().cloned().collect::<Vec<_>>().join(", ")),
        }
    }
    Ok(())
}

pub fn tenma_config(profile: &str) -> Result<TenmaConfig> {
    let path = configs_dir().join("policies/tenma.toml");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    tenma_config_from(&text, &path, profile)
}

fn tenma_config_from(text: &str, path: &Path, profile: &str) -> Result<TenmaConfig> {
    let file: toml::Table = toml::from_str(text).with_context(|| format!("parsing {}", path.display()))?;
    let Some(table) = file.get(profile) else {
        bail!("{}: no [{profile}] table (profiles: {})", path.display(), file.keys().cloned().collect::<Vec<_>>().join(", "));
    };
    let mut cfg = serde_json::to_value(TenmaConfig::paper())?;
    let over = serde_json::to_value(table)?;
    merge(&mut cfg, &over, "").with_context(|| format!("{} [{profile}]", path.display()))?;
    serde_json::from_value(cfg).with_context(|| format!("{} [{profile}]: invalid value", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_profile_resolves() {
        for p in PROFILES {
            tenma_config(p).unwrap();
        }
        assert_eq!(tenma_config("paper").unwrap(), TenmaConfig::paper());
        assert_eq!(tenma_config("quick").unwrap().dim, 128);
    }

    #[test]
    fn a_misspelt_key_names_the_file_and_key() {
        let err = tenma_config_from("[quick]\ndimm = 3\n", Path::new("x.toml"), "quick").unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("x.toml") && msg.contains("dimm"), "{msg}");
        let err = tenma_config_from("[quick]\ndim = \"big\"\n", Path::new("x.toml"), "quick").unwrap_err();
        assert!(format!("{err:#}").contains("x.toml [quick]"), "{err:#}");
        assert!(tenma_config_from("[quick]\n", Path::new("x.toml"), "huge").is_err());
    }
}
