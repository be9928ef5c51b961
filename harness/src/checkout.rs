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

/// A source revision: the commit, and whether there were uncommitted changes on top of it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Revision {
    /// `git rev-parse --short=10 HEAD`, or "unknown" outside a git checkout.
    pub commit: String,
    pub dirty: bool,
}

impl Revision {
    /// The code that runs: the commit the binary was compiled from (`harness/build.rs`), dirty
    /// when that code had uncommitted changes or the checkout the binary reads its
    /// configuration from has them now.
    pub fn current() -> Self {
        let built = Self::parse(env!("TENMA_BUILD_REVISION"));
        let checkout_dirty = Self::of_checkout().is_some_and(|c| c.dirty);
        Self { dirty: built.dirty || checkout_dirty, ..built }
    }

    /// `<commit>` or `<commit>-dirty`.
    fn parse(text: &str) -> Self {
        match text.strip_suffix("-dirty") {
            Some(commit) => Self { commit: commit.into(), dirty: true },
            None => Self { commit: text.into(), dirty: false },
        }
    }

    /// The checkout's own revision (any tracked file changed counts), `None` outside git.
    fn of_checkout() -> Option<Self> {
        let commit = git(&["rev-parse", "--short=10", "HEAD"])?;
        let dirty =
            git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
        Some(Self { commit, dirty })
    }

    /// Refuses, unless the caller allows it, uncommitted changes in the code or configuration,
    /// and a binary built from a commit whose code or configuration differ from the checkout's
    /// (the configuration read would not be the one committed with its code): a committed table
    /// must name the code that made it. A checkout that moved on by results or documents alone
    /// is the binary's commit as far as a run can tell.
    pub fn require_clean(&self, allow_dirty: bool) -> Result<()> {
        match self.refusal(Self::of_checkout().as_ref(), inputs_differ) {
            Some(why) if !allow_dirty => bail!(
                "{why}, or pass --allow-dirty (recorded in every episode row) for a run that is not a committed result"
            ),
            _ => Ok(()),
        }
    }

    /// Why a run from this revision, with the checkout at `checkout`, is not a committed result;
    /// `differ(a, b)` says whether commits a and b hold different code or configuration.
    fn refusal(
        &self,
        checkout: Option<&Self>,
        differ: impl Fn(&str, &str) -> bool,
    ) -> Option<String> {
        if self.dirty {
            return Some(format!(
                "the source tree at {} has uncommitted changes: commit them and rebuild",
                self.commit
            ));
        }
        checkout.filter(|c| c.commit != self.commit && differ(&self.commit, &c.commit)).map(|c| {
            format!(
                "this tenma was built from {}, the checkout is at {} with other code or configs: rebuild it (`just build`)",
                self.commit, c.commit
            )
        })
    }
}

/// What a run reads from the checkout besides results: the code and the configuration.
const INPUTS: [&str; 7] =
    ["harness", "policies", "tasks", "build", "configs", "Cargo.toml", "Cargo.lock"];

/// Whether commits `a` and `b` of the checkout differ in [`INPUTS`] (an unknown commit counts
/// as differing).
fn inputs_differ(a: &str, b: &str) -> bool {
    git(&[&["diff", "--quiet", a, b, "--"], &INPUTS[..]].concat()).is_none()
}

/// `git ARGS` in the checkout: its trimmed output, `None` if git fails or there is no checkout.
fn git(args: &[&str]) -> Option<String> {
    std::process::Command::new("git")
        .args(args)
        .current_dir(root().ok()?)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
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
    fn a_dirty_tree_or_a_stale_binary_is_refused_unless_allowed() {
        let clean = Revision { commit: "abc".into(), dirty: false };
        let dirty = Revision { commit: "abc".into(), dirty: true };
        let moved = Revision { commit: "def".into(), dirty: false };
        let (always, never) = (|_: &str, _: &str| true, |_: &str, _: &str| false);
        assert_eq!(clean.refusal(Some(&clean), always), None);
        assert_eq!(clean.refusal(None, always), None);
        assert!(dirty.refusal(None, never).unwrap().contains("uncommitted changes"));
        assert!(
            clean
                .refusal(Some(&moved), always)
                .unwrap()
                .contains("built from abc, the checkout is at def")
        );
        // Moved on by results or documents alone: the same inputs, so no refusal.
        assert_eq!(clean.refusal(Some(&moved), never), None);
        assert!(dirty.require_clean(true).is_ok());
        let err = dirty.require_clean(false).unwrap_err().to_string();
        assert!(err.contains("--allow-dirty"), "{err}");
        assert_eq!(
            (clean.to_string(), dirty.to_string()),
            ("abc".to_string(), "abc-dirty".to_string())
        );
        assert_eq!((Revision::parse("abc"), Revision::parse("abc-dirty")), (clean, dirty));
    }

    #[test]
    fn commits_differ_by_code_or_configuration_not_by_results() {
        let Some(history) = git(&["rev-list", "--first-parent", "--max-count=40", "HEAD"]) else {
            return;
        };
        let commits: Vec<&str> = history.lines().collect();
        assert!(!inputs_differ(commits[0], commits[0]));
        assert!(inputs_differ(commits[0], "not-a-commit"));
        // Against the files each step of this repository's own history changed.
        let (mut code, mut other) = (0, 0);
        for pair in commits.windows(2) {
            let files = git(&["diff", "--name-only", pair[1], pair[0]]).unwrap_or_default();
            let reads = files
                .lines()
                .any(|f| INPUTS.iter().any(|i| f == *i || f.starts_with(&format!("{i}/"))));
            assert_eq!(inputs_differ(pair[1], pair[0]), reads, "{} -> {}", pair[1], pair[0]);
            if reads { code += 1 } else { other += 1 }
        }
        assert!(commits.len() < 40 || (code > 0 && other > 0), "{code} {other}");
    }

    #[test]
    fn the_binary_names_the_commit_it_was_built_from() {
        let built = Revision::parse(env!("TENMA_BUILD_REVISION"));
        if let Some(head) = git(&["rev-parse", "--short=10", "HEAD"]) {
            assert_eq!(built.commit, head);
        }
        assert_eq!(Revision::current().commit, built.commit);
    }
}
