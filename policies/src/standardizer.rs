//! The cross-embodiment standardizer (paper, "Proprioceptive & Action Data Standardization"):
//! every embodiment's state and action vectors are placed into one fixed table of canonical slots
//! with a binary mask of active slots, then min-max scaled to [-1, 1] with statistics kept per
//! embodiment id (or per embodiment and task, [`StatsScope::Task`]). The inverse is exact, for
//! deployment.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Result, invalid};

/// Arms in the canonical table.
pub const MAX_ARMS: usize = 2;
/// Joint position / velocity slots per arm.
pub const MAX_JOINTS: usize = 7;

/// What a group of slots holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SlotKind {
    JointPos,
    JointVel,
    Gripper,
    EePos,
    /// The first two columns of the rotation matrix (Zhou et al. 2019).
    EeRot6d,
}

const KINDS: [SlotKind; 5] =
    [SlotKind::JointPos, SlotKind::JointVel, SlotKind::Gripper, SlotKind::EePos, SlotKind::EeRot6d];

impl SlotKind {
    pub fn capacity(self) -> usize {
        match self {
            SlotKind::JointPos | SlotKind::JointVel => MAX_JOINTS,
            SlotKind::Gripper => 1,
            SlotKind::EePos => 3,
            SlotKind::EeRot6d => 6,
        }
    }

    fn offset_in_arm(self) -> usize {
        KINDS.iter().take_while(|&&k| k != self).map(|k| k.capacity()).sum()
    }
}

/// Slots per arm (7 + 7 + 1 + 3 + 6).
pub const SLOTS_PER_ARM: usize = 24;
/// Length of every standardized state and action vector.
pub const NUM_SLOTS: usize = MAX_ARMS * SLOTS_PER_ARM;

/// The canonical slot of entry `k` of `kind` on `arm`.
pub fn slot_index(arm: usize, kind: SlotKind, k: usize) -> Option<usize> {
    (arm < MAX_ARMS && k < kind.capacity()).then(|| arm * SLOTS_PER_ARM + kind.offset_in_arm() + k)
}

/// A contiguous block of an embodiment's own vector: `count` entries of `kind` on `arm`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Field {
    pub arm: usize,
    pub kind: SlotKind,
    pub count: usize,
}

/// How one embodiment's state and action vectors (concatenations of fields) map onto slots.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Embodiment {
    pub id: String,
    pub state: Vec<Field>,
    pub action: Vec<Field>,
}

fn slots_of(fields: &[Field], what: &'static str) -> Result<Vec<usize>> {
    let mut slots = Vec::new();
    for f in fields {
        if f.count > f.kind.capacity() || f.arm >= MAX_ARMS {
            return Err(invalid(
                what,
                format!("{f:?} exceeds the table ({MAX_ARMS} arms, {} slots)", f.kind.capacity()),
            ));
        }
        for k in 0..f.count {
            let s = slot_index(f.arm, f.kind, k).expect("checked above");
            if slots.contains(&s) {
                return Err(invalid(what, format!("{f:?} maps twice onto slot {s}")));
            }
            slots.push(s);
        }
    }
    Ok(slots)
}

/// Min-max scaling of one vector layout: y[slot] = x * scale + offset on the active slots.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scaler {
    /// Canonical slot of each entry of the embodiment's own vector.
    pub slots: Vec<usize>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
}

/// Ranges below this are treated as constant (Diffusion Policy's `range_eps`).
const RANGE_EPS: f32 = 1e-4;

impl Scaler {
    fn fit<'a>(
        slots: Vec<usize>,
        rows: impl IntoIterator<Item = &'a [f32]>,
        what: &'static str,
    ) -> Result<Self> {
        let dim = slots.len();
        let (mut min, mut max) = (vec![f32::INFINITY; dim], vec![f32::NEG_INFINITY; dim]);
        let mut count = 0;
        for row in rows {
            check_len(row.len(), dim, what)?;
            for (i, &x) in row.iter().enumerate() {
                if !x.is_finite() {
                    return Err(invalid(what, format!("non-finite value {x} in dimension {i}")));
                }
                min[i] = min[i].min(x);
                max[i] = max[i].max(x);
            }
            count += 1;
        }
        if count == 0 {
            return Err(invalid(what, "no data to compute statistics from"));
        }
        // Degenerate (constant) dimensions are centred, not scaled: y = x - min.
        let scale: Vec<f32> = min
            .iter()
            .zip(&max)
            .map(|(lo, hi)| if hi - lo < RANGE_EPS { 1.0 } else { 2.0 / (hi - lo) })
            .collect();
        let offset = min
            .iter()
            .zip(&max)
            .zip(&scale)
            .map(|((lo, hi), s)| if hi - lo < RANGE_EPS { -lo } else { -1.0 - s * lo })
            .collect();
        Ok(Self { slots, min, max, scale, offset })
    }

    /// Own layout -> canonical [NUM_SLOTS], zeros in inactive slots.
    pub fn standardize(&self, raw: &[f32]) -> Result<Vec<f32>> {
        check_len(raw.len(), self.slots.len(), "standardize input")?;
        let mut out = vec![0.0; NUM_SLOTS];
        for (i, &s) in self.slots.iter().enumerate() {
            out[s] = raw[i] * self.scale[i] + self.offset[i];
        }
        Ok(out)
    }

    /// Canonical [NUM_SLOTS] -> own layout (inactive slots are ignored).
    pub fn destandardize(&self, canonical: &[f32]) -> Result<Vec<f32>> {
        check_len(canonical.len(), NUM_SLOTS, "destandardize input")?;
        Ok(self
            .slots
            .iter()
            .enumerate()
            .map(|(i, &s)| (canonical[s] - self.offset[i]) / self.scale[i])
            .collect())
    }

    /// 1 on active slots, 0 elsewhere.
    pub fn mask(&self) -> Vec<f32> {
        let mut m = vec![0.0; NUM_SLOTS];
        self.slots.iter().for_each(|&s| m[s] = 1.0);
        m
    }

    /// Tensor form of [`Self::standardize`] over the last dimension: [..., own] -> [..., NUM_SLOTS].
    pub fn standardize_tensor(&self, raw: &Tensor) -> Result<Tensor> {
        map_rows(raw, self.slots.len(), NUM_SLOTS, |r| self.standardize(r))
    }

    /// Tensor form of [`Self::destandardize`]: [..., NUM_SLOTS] -> [..., own].
    pub fn destandardize_tensor(&self, canonical: &Tensor) -> Result<Tensor> {
        map_rows(canonical, NUM_SLOTS, self.slots.len(), |r| self.destandardize(r))
    }

    pub fn mask_tensor(&self, dev: &Device) -> Result<Tensor> {
        Ok(Tensor::from_vec(self.mask(), NUM_SLOTS, dev)?)
    }
}

fn check_len(got: usize, want: usize, what: &'static str) -> Result<()> {
    if got != want {
        return Err(invalid(what, format!("expected {want} values, got {got}")));
    }
    Ok(())
}

fn map_rows(
    x: &Tensor,
    din: usize,
    dout: usize,
    f: impl Fn(&[f32]) -> Result<Vec<f32>>,
) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    check_len(*dims.last().unwrap_or(&0), din, "tensor last dimension")?;
    let flat = x.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let mut out = Vec::with_capacity(flat.len() / din.max(1) * dout);
    for row in flat.chunks_exact(din) {
        out.extend(f(row)?);
    }
    let mut shape = dims;
    *shape.last_mut().expect("rank >= 1") = dout;
    Ok(Tensor::from_vec(out, shape, x.device())?)
}

/// Statistics of one embodiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmbodimentStats {
    pub embodiment: Embodiment,
    pub state: Scaler,
    /// Scales actions as [`Self::frame`] expresses them.
    pub action: Scaler,
    /// Absent in files written before relative actions existed, which were absolute.
    #[serde(default)]
    pub frame: ActionFrame,
}

/// Where an action chunk's end-effector positions are measured from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionFrame {
    /// World coordinates, as recorded (the paper).
    #[default]
    Absolute,
    /// Each arm's `ee_pos` actions minus that arm's `ee_pos` state at the observation the
    /// chunk is predicted from (UMI's relative trajectories; orientation and gripper stay
    /// absolute). Why: a motion that repeats wherever it happens, such as stirring's circle
    /// about a bowl that stands somewhere new in every scene, is then the same chunk
    /// everywhere, where in world coordinates the model must first place the bowl to within
    /// millimetres.
    Relative,
}

impl EmbodimentStats {
    /// (action index, state index) of every `ee_pos` entry, in the embodiment's own layouts:
    /// what [`ActionFrame::Relative`] subtracts. An action `ee_pos` without its state
    /// counterpart is an error.
    pub fn relative_pairs(embodiment: &Embodiment) -> Result<Vec<(usize, usize)>> {
        let start = |fields: &[Field], arm: usize| {
            let mut at = 0;
            for f in fields {
                if f.arm == arm && f.kind == SlotKind::EePos {
                    return Some((at, f.count));
                }
                at += f.count;
            }
            None
        };
        let mut pairs = Vec::new();
        for arm in 0..MAX_ARMS {
            let Some((a, count)) = start(&embodiment.action, arm) else { continue };
            match start(&embodiment.state, arm) {
                Some((s, n)) if n == count => pairs.extend((0..count).map(|k| (a + k, s + k))),
                _ => {
                    return Err(invalid(
                        "relative actions",
                        format!(
                            "{}: arm {arm}'s ee_pos actions have no ee_pos state of the same size to be relative to",
                            embodiment.id
                        ),
                    ));
                }
            }
        }
        Ok(pairs)
    }

    /// A raw action in [`Self::frame`]'s terms, from the raw state it is predicted from.
    pub fn to_frame(&self, action: &[f32], state: &[f32]) -> Result<Vec<f32>> {
        self.shift(action, state, -1.0)
    }

    /// The inverse of [`Self::to_frame`]: the raw world-frame action to execute.
    pub fn from_frame(&self, action: &[f32], state: &[f32]) -> Result<Vec<f32>> {
        self.shift(action, state, 1.0)
    }

    fn shift(&self, action: &[f32], state: &[f32], sign: f32) -> Result<Vec<f32>> {
        check_len(action.len(), self.action.slots.len(), "action in its frame")?;
        check_len(state.len(), self.state.slots.len(), "state an action is relative to")?;
        let mut out = action.to_vec();
        if self.frame == ActionFrame::Relative {
            for (a, s) in Self::relative_pairs(&self.embodiment)? {
                out[a] += sign * state[s];
            }
        }
        Ok(out)
    }
}

/// Whose data one set of statistics is fitted over.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StatsScope {
    /// All of an embodiment's episodes, whatever the task (the paper's standardizer).
    #[default]
    Embodiment,
    /// Each (embodiment, task) dataset's own episodes, as Octo and OpenVLA normalise per
    /// dataset. Why: min-max scaling over several tasks stretches one task's small workspace
    /// into a corner of [-1, 1], and the same error in the model's output then moves the tool
    /// further (pick_cup's y actions span 0.10 m, the four tasks' 0.38 m).
    Task,
}

/// The statistics store, keyed by embodiment id or, under [`StatsScope::Task`],
/// `embodiment/task` ([`Self::key`]); serialisable as JSON.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Standardizer {
    /// Absent in files written before per-task statistics existed, which were per embodiment.
    #[serde(default)]
    pub scope: StatsScope,
    pub embodiments: BTreeMap<String, EmbodimentStats>,
}

impl Standardizer {
    pub fn new(scope: StatsScope) -> Self {
        Self { scope, embodiments: BTreeMap::new() }
    }

    /// Where the statistics of `task`'s episodes on `embodiment` are kept.
    pub fn key(&self, embodiment: &str, task: &str) -> String {
        match self.scope {
            StatsScope::Embodiment => embodiment.to_string(),
            StatsScope::Task => format!("{embodiment}/{task}"),
        }
    }

    /// The statistics that `task`'s episodes on `embodiment` are scaled by.
    pub fn for_task(&self, embodiment: &str, task: &str) -> Result<&EmbodimentStats> {
        self.get(&self.key(embodiment, task))
    }

    /// Computes and stores the min/max of `states` and `actions` (rows in the embodiment's own
    /// layouts, the actions already in `frame`'s terms: [`EmbodimentStats::to_frame`]) under
    /// `key` ([`Self::key`]), replacing earlier statistics there.
    pub fn fit<'a, 'b>(
        &mut self,
        key: &str,
        embodiment: Embodiment,
        frame: ActionFrame,
        states: impl IntoIterator<Item = &'a [f32]>,
        actions: impl IntoIterator<Item = &'b [f32]>,
    ) -> Result<&EmbodimentStats> {
        if frame == ActionFrame::Relative {
            EmbodimentStats::relative_pairs(&embodiment)?;
        }
        let state =
            Scaler::fit(slots_of(&embodiment.state, "state layout")?, states, "state data")?;
        let action =
            Scaler::fit(slots_of(&embodiment.action, "action layout")?, actions, "action data")?;
        self.embodiments
            .insert(key.to_string(), EmbodimentStats { embodiment, state, action, frame });
        Ok(&self.embodiments[key])
    }

    pub fn get(&self, id: &str) -> Result<&EmbodimentStats> {
        self.embodiments.get(id).ok_or_else(|| {
            let known: Vec<_> = self.embodiments.keys().collect();
            invalid("embodiment", format!("no statistics for {id:?} (known: {known:?})"))
        })
    }

    pub fn to_json(&self) -> Result<String> {
        serde_json::to_string_pretty(self).map_err(|e| invalid("standardizer", e.to_string()))
    }

    pub fn from_json(s: &str) -> Result<Self> {
        serde_json::from_str(s).map_err(|e| invalid("standardizer JSON", e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bimanual() -> Embodiment {
        let arm = |arm| {
            vec![
                Field { arm, kind: SlotKind::JointPos, count: 6 },
                Field { arm, kind: SlotKind::Gripper, count: 1 },
            ]
        };
        let state = [arm(0), arm(1)].concat();
        let action = vec![
            Field { arm: 0, kind: SlotKind::EePos, count: 3 },
            Field { arm: 0, kind: SlotKind::EeRot6d, count: 6 },
            Field { arm: 1, kind: SlotKind::Gripper, count: 1 },
        ];
        Embodiment { id: "bimanual".into(), state, action }
    }

    fn rows(n: usize, dim: usize, constant_dim: usize) -> Vec<Vec<f32>> {
        (0..n)
            .map(|i| {
                (0..dim)
                    .map(|d| {
                        if d == constant_dim {
                            0.7
                        } else {
                            ((i * 7 + d * 13) % 11) as f32 * 0.37 - 1.9 + d as f32
                        }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn table_layout() {
        assert_eq!(slot_index(0, SlotKind::JointPos, 0), Some(0));
        assert_eq!(slot_index(0, SlotKind::Gripper, 0), Some(14));
        assert_eq!(slot_index(0, SlotKind::EeRot6d, 5), Some(23));
        assert_eq!(slot_index(1, SlotKind::JointPos, 0), Some(24));
        assert_eq!(slot_index(1, SlotKind::EeRot6d, 5), Some(NUM_SLOTS - 1));
        assert_eq!(slot_index(2, SlotKind::JointPos, 0), None);
        assert_eq!(slot_index(0, SlotKind::EePos, 3), None);
    }

    #[test]
    fn round_trip_masks_and_range() -> Result<()> {
        let (states, actions) = (rows(20, 14, 99), rows(20, 10, 3));
        let mut st = Standardizer::default();
        let stats = st.fit(
            "bimanual",
            bimanual(),
            ActionFrame::Absolute,
            states.iter().map(|r| r.as_slice()),
            actions.iter().map(|r| r.as_slice()),
        )?;
        let mask = stats.state.mask();
        assert_eq!(mask.iter().sum::<f32>(), 14.0);
        assert_eq!(mask[5], 1.0);
        assert_eq!(mask[6], 0.0, "joint 7 of arm 0 is absent");
        assert_eq!(mask[14], 1.0, "gripper of arm 0");
        assert_eq!(mask[24 + 14], 1.0, "gripper of arm 1");
        for r in &states {
            let y = stats.state.standardize(r)?;
            assert!(y.iter().all(|v| (-1.0 - 1e-6..=1.0 + 1e-6).contains(v)));
            assert!(
                y.iter().zip(&mask).all(|(v, m)| *m == 1.0 || *v == 0.0),
                "inactive slots are zero"
            );
            let back = stats.state.destandardize(&y)?;
            for (a, b) in r.iter().zip(back) {
                assert!((a - b).abs() <= 1e-6 * a.abs().max(1.0), "{a} vs {b}");
            }
        }
        // The extremes map onto -1 and 1 exactly.
        let lo: Vec<f32> = stats.state.min.clone();
        assert!(
            stats
                .state
                .standardize(&lo)?
                .iter()
                .zip(&mask)
                .all(|(v, m)| *m == 0.0 || (*v + 1.0).abs() < 1e-6)
        );
        Ok(())
    }

    #[test]
    fn degenerate_dimension_is_centred_not_divided() -> Result<()> {
        let (states, actions) = (rows(5, 14, 2), rows(5, 10, 3));
        let mut st = Standardizer::default();
        let stats = st
            .fit(
                "bimanual",
                bimanual(),
                ActionFrame::Absolute,
                states.iter().map(|r| r.as_slice()),
                actions.iter().map(|r| r.as_slice()),
            )?
            .clone();
        // Action dim 3 (first EE rotation entry) is constant 0.7.
        let y = stats.action.standardize(&actions[0])?;
        let slot = slot_index(0, SlotKind::EeRot6d, 0).unwrap();
        assert_eq!(y[slot], 0.0);
        assert!(y.iter().all(|v| v.is_finite()));
        let mut moved = actions[0].clone();
        moved[3] = 0.9;
        let y = stats.action.standardize(&moved)?;
        assert!((y[slot] - 0.2).abs() < 1e-6, "unit scale around the constant");
        let back = stats.action.destandardize(&y)?;
        assert!((back[3] - 0.9).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn tensors_json_and_errors() -> Result<()> {
        let (states, actions) = (rows(8, 14, 99), rows(8, 10, 99));
        let mut st = Standardizer::default();
        st.fit(
            "bimanual",
            bimanual(),
            ActionFrame::Absolute,
            states.iter().map(|r| r.as_slice()),
            actions.iter().map(|r| r.as_slice()),
        )?;
        let st = Standardizer::from_json(&st.to_json()?)?;
        let stats = st.get("bimanual")?;
        let flat: Vec<f32> = actions.concat();
        let t = Tensor::from_vec(flat.clone(), (2, 4, 10), &Device::Cpu)?;
        let y = stats.action.standardize_tensor(&t)?;
        assert_eq!(y.dims(), &[2, 4, NUM_SLOTS]);
        let back = stats.action.destandardize_tensor(&y)?.flatten_all()?.to_vec1::<f32>()?;
        assert!(flat.iter().zip(back).all(|(a, b)| (a - b).abs() <= 1e-6 * a.abs().max(1.0)));
        assert!(st.get("other").unwrap_err().to_string().contains("bimanual"));
        assert!(stats.state.standardize(&[0.0; 3]).is_err());
        let bad = Embodiment {
            id: "x".into(),
            state: vec![Field { arm: 0, kind: SlotKind::JointPos, count: 8 }],
            action: vec![],
        };
        assert!(
            Standardizer::default()
                .fit("x", bad, ActionFrame::Absolute, [[0f32; 8].as_slice()], [])
                .is_err()
        );
        Ok(())
    }

    #[test]
    fn per_task_statistics_are_kept_apart_and_survive_json() -> Result<()> {
        let mut st = Standardizer::new(StatsScope::Task);
        let (narrow, wide) = (rows(6, 10, 3), rows(6, 10, 99));
        let states = rows(6, 14, 2);
        let fit = |st: &mut Standardizer, task: &str, actions: &[Vec<f32>]| -> Result<()> {
            let key = st.key("bimanual", task);
            st.fit(
                &key,
                bimanual(),
                ActionFrame::Absolute,
                states.iter().map(|r| r.as_slice()),
                actions.iter().map(|r| r.as_slice()),
            )?;
            Ok(())
        };
        fit(&mut st, "pick_cup", &narrow)?;
        fit(&mut st, "pour", &wide)?;
        let st = Standardizer::from_json(&st.to_json()?)?;
        assert_eq!(st.scope, StatsScope::Task);
        let (a, b) = (st.for_task("bimanual", "pick_cup")?, st.for_task("bimanual", "pour")?);
        assert_ne!(a.action.scale, b.action.scale, "each task scaled by its own range");
        assert_eq!(a.action.mask(), b.action.mask(), "one embodiment, one mask");
        let err = st.for_task("bimanual", "stirring").unwrap_err().to_string();
        assert!(err.contains("bimanual/stirring") && err.contains("bimanual/pick_cup"), "{err}");
        // A file from before scopes existed reads as per embodiment.
        let old = Standardizer::from_json(r#"{"embodiments": {}}"#)?;
        assert_eq!(
            (old.scope, old.key("bimanual", "pour")),
            (StatsScope::Embodiment, "bimanual".to_string())
        );
        Ok(())
    }

    #[test]
    fn relative_actions_are_measured_from_each_arms_own_state_and_back() -> Result<()> {
        let arm = |arm| {
            vec![
                Field { arm, kind: SlotKind::JointPos, count: 2 },
                Field { arm, kind: SlotKind::EePos, count: 3 },
            ]
        };
        let action = |arm| {
            vec![
                Field { arm, kind: SlotKind::EePos, count: 3 },
                Field { arm, kind: SlotKind::Gripper, count: 1 },
            ]
        };
        let body = Embodiment {
            id: "two".into(),
            state: [arm(0), arm(1)].concat(),
            action: [action(0), action(1)].concat(),
        };
        // State: [q0 q1 x y z] per arm; action: [x y z gripper] per arm.
        assert_eq!(
            EmbodimentStats::relative_pairs(&body)?,
            vec![(0, 2), (1, 3), (2, 4), (4, 7), (5, 8), (6, 9)]
        );
        let state = [9.0, 9.0, 0.1, 0.2, 0.3, 9.0, 9.0, -0.1, -0.2, -0.3];
        let act = [0.15, 0.2, 0.25, 1.0, -0.1, -0.1, -0.1, 0.0];
        let mut st = Standardizer::default();
        let stats = st.fit(
            "two",
            body.clone(),
            ActionFrame::Relative,
            [state.as_slice()],
            [act.as_slice()],
        )?;
        let rel = stats.to_frame(&act, &state)?;
        let want = [0.05, 0.0, -0.05, 1.0, 0.0, 0.1, 0.2, 0.0];
        assert!(rel.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6), "{rel:?}");
        let back = stats.from_frame(&rel, &state)?;
        assert!(back.iter().zip(act).all(|(a, b)| (a - b).abs() < 1e-6), "{back:?}");
        // Absolute statistics leave actions as they are; files without the field are absolute.
        let mut abs = stats.clone();
        abs.frame = ActionFrame::Absolute;
        assert_eq!(abs.to_frame(&act, &state)?, act.to_vec());
        let mut json: serde_json::Value = serde_json::to_value(&abs).unwrap();
        json.as_object_mut().unwrap().remove("frame");
        assert_eq!(
            serde_json::from_value::<EmbodimentStats>(json).unwrap().frame,
            ActionFrame::Absolute
        );
        // An arm whose actions are positions but whose state has none cannot be relative.
        let blind = Embodiment {
            state: vec![Field { arm: 0, kind: SlotKind::JointPos, count: 2 }],
            ..body
        };
        let err = Standardizer::default()
            .fit("blind", blind, ActionFrame::Relative, [[0f32; 2].as_slice()], [act.as_slice()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("arm 0") && err.contains("ee_pos"), "{err}");
        Ok(())
    }
}
