//! The checkout `tenma` reads its configuration from and writes its runs into (`configs/`,
//! `results/`, `third_party/`), found when the binary runs rather than where it was built, and
//! its revision, which every committed result names.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};

/// The environment variable that names the checkout.
pub const HOME_ENV: &str = "TENMA_HOME";

/// What marks a folder as the checkout.
const MARKER: &str = "configs/experiment";

/// The checkout: `$TENMA_HOME`, else the nearest folder holding `configs/experiment/` at or
/// above the current directory, else at or above the executable's folder.
pub fn root() -> Result<PathBuf> {
    if let Some(home) = std::env::var_os(HOME_ENV) {
        let home = PathBuf::from(home);
        if !home.join(MARKER).is_dir() {
            bail!(
                "{HOME_ENV}={} holds no {MARKER}/: set {HOME_ENV} to the Tenma-sim checkout",
                home.display()
            );
        }
        return Ok(home);
    }
    let cwd = std::env::current_dir().ok();
    let exe = std::env::current_exe().ok();
    let starts = [cwd.as_deref(), exe.as_deref().and_then(Path::parent)];
    match starts.into_iter().flatten().find_map(|start| {
        start.ancestors().find(|dir| dir.join(MARKER).is_dir()).map(Path::to_path_buf)
    }) {
        Some(root) => Ok(root),
        None => bail!(
            "no Tenma-sim checkout (a folder holding {MARKER}/) at or above the current directory \
             ({}) or the tenma binary ({}): run tenma inside the checkout or set {HOME_ENV} to it",
            cwd.as_deref().map_or("unknown".into(), |d| d.display().to_string()),
            exe.as_deref().map_or("unknown".into(), |e| e.display().to_string()),
        ),
    }
}

/// `configs/` of the checkout.
pub fn configs() -> Result<PathBuf> {
    Ok(root()?.join("configs"))
}

/// The source tree's revision: the commit, and whether the tree has uncommitted changes to
/// tracked files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Revision {
    /// `git rev-parse --short=10 HEAD`, or "unknown" outside a git checkout.
    pub commit: String,
    pub dirty: bool,
}

impl Revision {
    /// The revision of the checkout the binary reads its configs from.
    pub fn current() -> Self {
        let home = root().ok();
        let git = |args: &[&str]| {
            std::process::Command::new("git")
                .args(args)
                .current_dir(home.as_ref()?)
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        };
        match git(&["rev-parse", "--short=10", "HEAD"]) {
            Some(commit) => {
                let dirty = git(&["status", "--porcelain", "--untracked-files=no"])
                    .is_some_and(|s| !s.is_empty());
                Self { commit, dirty }
            }
            None => Self { commit: "unknown".into(), dirty: false },
        }
    }

    /// Refuses a tree with uncommitted changes unless the caller allows it: a committed table
    /// must name the code that made it.
    pub fn require_clean(&self, allow_dirty: bool) -> Result<()> {
        if self.dirty && !allow_dirty {
            bail!(
                "the source tree at {} has uncommitted changes: commit them, or pass --allow-dirty (recorded in every episode row) for a run that is not a committed result",
                self.commit
            );
        }
        Ok(())
    }
}

impl std::fmt::Display for Revision {
    /// `<commit>` or `<commit>-dirty`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}{}", self.commit, if self.dirty { "-dirty" } else { "" })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dirty_tree_is_refused_unless_allowed() {
        let clean = Revision { commit: "abc".into(), dirty: false };
        let dirty = Revision { commit: "abc".into(), dirty: true };
        assert!(clean.require_clean(false).is_ok());
        assert!(dirty.require_clean(true).is_ok());
        let err = dirty.require_clean(false).unwrap_err().to_string();
        assert!(err.contains("--allow-dirty"), "{err}");
        assert_eq!(
            (clean.to_string(), dirty.to_string()),
            ("abc".to_string(), "abc-dirty".to_string())
        );
    }
}
