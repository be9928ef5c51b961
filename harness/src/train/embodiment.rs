//! How the recorded bimanual FR5-class robot maps onto the standardizer's canonical slots.

use anyhow::{Result, bail};
use policies::standardizer::{Embodiment, Field, SlotKind};
use tasks::layout::{self, ActionMode};
use tasks::EpisodeMeta;

pub use crate::demos::EMBODIMENT;

/// The layouts of `tasks::layout`: per arm, proprio `[joint_pos 6, joint_vel 6, gripper,
/// ee_pos 3, ee_rot6d 6]` and end-effector action `[ee_pos 3, ee_rot6d 6, gripper]`.
pub fn bimanual_fr5() -> Embodiment {
    let field = |arm, kind, count| Field { arm, kind, count };
    let state = (0..2)
        .flat_map(|arm| {
            [
                field(arm, SlotKind::JointPos, 6),
                field(arm, SlotKind::JointVel, 6),
                field(arm, SlotKind::Gripper, 1),
                field(arm, SlotKind::EePos, 3),
                field(arm, SlotKind::EeRot6d, 6),
            ]
        })
        .collect();
    let action = (0..2)
        .flat_map(|arm| [field(arm, SlotKind::EePos, 3), field(arm, SlotKind::EeRot6d, 6), field(arm, SlotKind::Gripper, 1)])
        .collect();
    Embodiment { id: EMBODIMENT.to_string(), state, action }
}

/// Refuses an episode whose vectors are not laid out as [`bimanual_fr5`] assumes: the names
/// recorded in the file must be exactly those of the layout.
pub fn check_layout(meta: &EpisodeMeta) -> Result<()> {
    if meta.embodiment != EMBODIMENT {
        bail!("embodiment '{}', training knows only '{EMBODIMENT}'", meta.embodiment);
    }
    if meta.action_mode != ActionMode::EndEffector.name() {
        bail!("action_mode '{}', training expects '{}'", meta.action_mode, ActionMode::EndEffector.name());
    }
    if meta.proprio_names != layout::proprio_spec().element_names {
        bail!("proprio_names differ from the {EMBODIMENT} proprio layout");
    }
    if meta.action_names != layout::action_spec(ActionMode::EndEffector).element_names {
        bail!("action_names differ from the {EMBODIMENT} end-effector action layout");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mapping_covers_the_layouts() {
        let e = bimanual_fr5();
        let count = |f: &[Field]| f.iter().map(|f| f.count).sum::<usize>();
        assert_eq!(count(&e.state), layout::PROPRIO_DIM);
        assert_eq!(count(&e.action), ActionMode::EndEffector.dim());
    }
}
