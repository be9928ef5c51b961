//! Tenma against each other policy on the episodes they share: the same (task, variant, seed),
//! hence the same scene, for both. Per axis, the difference in success rate with Newcombe's
//! interval for paired proportions (Newcombe 1998, method 10: the two Wilson intervals combined
//! with the pairs' correlation), so a reader sees which differences hold beyond noise.

use std::collections::BTreeMap;

use super::table::{AXES, Z95, display_name};
use super::wilson;

/// The policy every other one is compared against.
pub const REFERENCE: &str = "tenma";

/// One episode's outcome, as the parquet file holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub policy: String,
    pub task: String,
    pub variant: String,
    pub seed: u64,
    pub success: bool,
}

/// The paired 2x2 table of two policies on shared episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Pairs {
    /// Both succeed.
    pub both: u32,
    /// Only the first succeeds.
    pub first: u32,
    /// Only the second succeeds.
    pub second: u32,
    /// Neither succeeds.
    pub neither: u32,
}

impl Pairs {
    pub fn n(&self) -> u32 {
        self.both + self.first + self.second + self.neither
    }

    /// First's success rate minus second's, in [-1, 1].
    pub fn difference(&self) -> f64 {
        (self.first as f64 - self.second as f64) / self.n().max(1) as f64
    }

    /// Newcombe's method 10 interval for the difference at `z`, with his correction of the
    /// correlation estimate (zero for small positive association, as in Fagerland, Lydersen &
    /// Laake's "square-and-add" interval).
    pub fn newcombe(&self, z: f64) -> (f64, f64) {
        let n = self.n();
        if n == 0 {
            return (-1.0, 1.0);
        }
        let (a, b, c, d) =
            (self.both as f64, self.first as f64, self.second as f64, self.neither as f64);
        let nf = n as f64;
        let (s1, s2) = (self.both + self.first, self.both + self.second);
        let (p1, p2) = (s1 as f64 / nf, s2 as f64 / nf);
        let ((l1, u1), (l2, u2)) = (wilson(s1, n, z), wilson(s2, n, z));
        let margins = (a + b) * (c + d) * (a + c) * (b + d);
        let phi = if margins == 0.0 {
            0.0
        } else {
            let cross = a * d - b * c;
            let corrected = if cross > nf / 2.0 {
                cross - nf / 2.0
            } else if cross >= 0.0 {
                0.0
            } else {
                cross
            };
            corrected / margins.sqrt()
        };
        let diff = p1 - p2;
        let lower =
            ((p1 - l1).powi(2) + (u2 - p2).powi(2) - 2.0 * phi * (p1 - l1) * (u2 - p2)).sqrt();
        let upper =
            ((p2 - l2).powi(2) + (u1 - p1).powi(2) - 2.0 * phi * (p2 - l2) * (u1 - p1)).sqrt();
        ((diff - lower).max(-1.0), (diff + upper).min(1.0))
    }
}

/// Tenma against one other policy on one axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    pub axis: String,
    pub other: String,
    pub pairs: Pairs,
}

impl Comparison {
    /// Whether the 95% interval excludes zero.
    pub fn holds(&self) -> bool {
        let (lo, hi) = self.pairs.newcombe(Z95);
        lo > 0.0 || hi < 0.0
    }
}

/// Every (axis, other policy) comparison with [`REFERENCE`], over the episodes both ran; the
/// bounds (`expert`, `noop`) and policies without shared episodes are left out. `order` gives the
/// policies' column order.
pub fn compare(outcomes: &[Outcome], order: &[String]) -> Vec<Comparison> {
    type Key<'a> = (&'a str, &'a str, u64);
    let mut by_policy: BTreeMap<&str, BTreeMap<Key, bool>> = BTreeMap::new();
    for o in outcomes {
        by_policy
            .entry(o.policy.as_str())
            .or_default()
            .insert((o.task.as_str(), o.variant.as_str(), o.seed), o.success);
    }
    let Some(reference) = by_policy.get(REFERENCE) else { return vec![] };
    let mut out = Vec::new();
    for (axis, _) in AXES {
        for other in order.iter().filter(|p| !matches!(p.as_str(), REFERENCE | "expert" | "noop")) {
            let Some(theirs) = by_policy.get(other.as_str()) else { continue };
            let mut pairs = Pairs::default();
            for (key, &ours) in reference.iter().filter(|(k, _)| k.1 == axis) {
                let Some(&theirs) = theirs.get(key) else { continue };
                match (ours, theirs) {
                    (true, true) => pairs.both += 1,
                    (true, false) => pairs.first += 1,
                    (false, true) => pairs.second += 1,
                    (false, false) => pairs.neither += 1,
                }
            }
            if pairs.n() > 0 {
                out.push(Comparison { axis: axis.to_string(), other: other.clone(), pairs });
            }
        }
    }
    out
}

/// `paired.csv`: one line per comparison, differences in percentage points.
pub fn csv(comparisons: &[Comparison]) -> String {
    let mut lines = vec!["axis,reference,other,pairs,both,reference_only,other_only,neither,difference_pp,ci95_lo_pp,ci95_hi_pp".to_string()];
    for c in comparisons {
        let p = c.pairs;
        let (lo, hi) = p.newcombe(Z95);
        lines.push(format!(
            "{},{},{},{},{},{},{},{},{:.2},{:.2},{:.2}",
            c.axis,
            display_name(REFERENCE),
            display_name(&c.other),
            p.n(),
            p.both,
            p.first,
            p.second,
            p.neither,
            100.0 * p.difference(),
            100.0 * lo,
            100.0 * hi
        ));
    }
    lines.join("\n") + "\n"
}

/// The comparisons as a Markdown section.
pub fn markdown(comparisons: &[Comparison]) -> String {
    if comparisons.is_empty() {
        return String::new();
    }
    let mut md = format!(
        "\n### {} minus each policy, paired on shared scenes\n\nSuccess-rate difference in percentage points with Newcombe's 95% interval for paired proportions; the pairs are episodes of the same (task, variant, seed). `holds`: the interval excludes 0.\n\n| Axis | Policy | pairs | {} only | policy only | difference | 95% interval | |\n|---|---|---|---|---|---|---|---|\n",
        display_name(REFERENCE),
        display_name(REFERENCE)
    );
    for c in comparisons {
        let title = AXES.iter().find(|(a, _)| *a == c.axis).map_or(c.axis.as_str(), |(_, t)| t);
        let (lo, hi) = c.pairs.newcombe(Z95);
        md += &format!(
            "| {title} | {} | {} | {} | {} | {:+.1} | [{:+.1}, {:+.1}] | {} |\n",
            display_name(&c.other),
            c.pairs.n(),
            c.pairs.first,
            c.pairs.second,
            100.0 * c.pairs.difference(),
            100.0 * lo,
            100.0 * hi,
            if c.holds() { "holds" } else { "within noise" }
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference: Fagerland, Lydersen & Laake's R package `contingencytables`, whose test suite
    /// gives `Newcombe_square_and_add_CI_paired_2x2` on the table [[59, 6], [16, 80]] (Cavo et
    /// al. 2012) as -0.0621 (95% CI -0.1186 to -0.0046).
    #[test]
    fn newcombe_matches_the_reference_package() {
        let p = Pairs { both: 59, first: 6, second: 16, neither: 80 };
        let (lo, hi) = p.newcombe(1.959_964);
        assert!((p.difference() + 0.0621).abs() < 5e-5, "{}", p.difference());
        assert!((lo + 0.1186).abs() < 5e-5 && (hi + 0.0046).abs() < 5e-5, "[{lo:.4}, {hi:.4}]");
        // Identical outcomes: no difference, and an interval around it that is not degenerate.
        let same = Pairs { both: 5, first: 0, second: 0, neither: 15 };
        let (lo, hi) = same.newcombe(1.959_964);
        assert!(lo < 0.0 && hi > 0.0, "[{lo}, {hi}]");
    }

    #[test]
    fn only_shared_episodes_are_paired() {
        let o = |policy: &str, seed, success| Outcome {
            policy: policy.into(),
            task: "pour".into(),
            variant: "in_distribution".into(),
            seed,
            success,
        };
        let outcomes = [
            o("tenma", 0, true),
            o("tenma", 1, true),
            o("tenma", 2, false),
            o("octo", 0, false),
            o("octo", 1, true),
            o("noop", 0, false),
        ];
        let order: Vec<String> = ["tenma", "octo", "noop"].map(String::from).to_vec();
        let c = compare(&outcomes, &order);
        assert_eq!(c.len(), 1);
        assert_eq!(
            (c[0].other.as_str(), c[0].pairs),
            ("octo", Pairs { both: 1, first: 1, second: 0, neither: 0 })
        );
        assert!(!c[0].holds());
        assert!(csv(&c).contains("in_distribution,Tenma,Octo,2,1,1,0,0,50.00,"));
    }
}
