//! The three evaluation variants and the object catalog they draw from.
//!
//! The catalog is `configs/tasks/variants.toml`, compiled in so that tests and experts always see
//! the file the repository ships; `Catalog::from_toml` reads an edited copy for ablations.

use rand::Rng;
use rand::seq::IndexedRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::objects::{Cup, Pan, Rack, Spoon, Vessel};
use crate::error::{Result, SimError};
use crate::rotation::{Vec3, axis_angle, mul_vec, normalize};
use crate::scene::{CameraPose, SceneParams, TABLE_HEIGHT};

pub const CATALOG_TOML: &str = include_str!("../../../configs/tasks/variants.toml");

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    InDistribution,
    ObjectShift,
    SceneShift,
}

impl Variant {
    pub const ALL: [Variant; 3] =
        [Variant::InDistribution, Variant::ObjectShift, Variant::SceneShift];

    pub fn name(self) -> &'static str {
        match self {
            Variant::InDistribution => "in_distribution",
            Variant::ObjectShift => "object_shift",
            Variant::SceneShift => "scene_shift",
        }
    }

    pub fn parse(s: &str) -> Option<Variant> {
        Variant::ALL.into_iter().find(|v| v.name() == s)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Family<T> {
    pub in_distribution: Vec<T>,
    pub object_shift: Vec<T>,
}

impl<T> Family<T> {
    /// The instances a variant draws from: scene_shift keeps the demonstration objects.
    pub fn for_variant(&self, variant: Variant) -> &[T] {
        match variant {
            Variant::InDistribution | Variant::SceneShift => &self.in_distribution,
            Variant::ObjectShift => &self.object_shift,
        }
    }

    pub fn sample(&self, variant: Variant, rng: &mut ChaCha8Rng) -> &T {
        self.for_variant(variant)
            .choose(rng)
            .expect("catalog families are checked non-empty at load")
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Beans {
    pub count: usize,
    pub radius: f64,
    pub mass: f64,
    pub friction: f64,
    pub rgba: [f32; 4],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneShift {
    pub table_rgba: Vec<[f32; 4]>,
    pub wall_rgba: Vec<[f32; 4]>,
    pub floor_rgba: Vec<[f32; 4]>,
    pub light_angle: f64,
    pub light_intensity: [f32; 2],
    pub light_tint: f32,
    pub camera_pos_jitter: f64,
    pub camera_angle_jitter: f64,
    pub layout_offset: f64,
    pub distractors: [usize; 2],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Catalog {
    pub cup: Family<Cup>,
    pub container: Family<Vessel>,
    pub bowl: Family<Vessel>,
    pub pan: Family<Pan>,
    pub rack: Family<Rack>,
    pub spoon: Family<Spoon>,
    pub beans: Beans,
    pub scene_shift: SceneShift,
}

impl Catalog {
    /// The catalog the repository ships.
    pub fn builtin() -> Catalog {
        Catalog::from_toml(CATALOG_TOML, "configs/tasks/variants.toml")
            .expect("the shipped catalog parses")
    }

    /// Parses a catalog; `origin` names the file in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Catalog> {
        let catalog: Catalog =
            toml::from_str(text).map_err(|e| SimError::Config(format!("{origin}: {e}")))?;
        let families: [(&str, usize, usize); 6] = [
            ("cup", catalog.cup.in_distribution.len(), catalog.cup.object_shift.len()),
            (
                "container",
                catalog.container.in_distribution.len(),
                catalog.container.object_shift.len(),
            ),
            ("bowl", catalog.bowl.in_distribution.len(), catalog.bowl.object_shift.len()),
            ("pan", catalog.pan.in_distribution.len(), catalog.pan.object_shift.len()),
            ("rack", catalog.rack.in_distribution.len(), catalog.rack.object_shift.len()),
            ("spoon", catalog.spoon.in_distribution.len(), catalog.spoon.object_shift.len()),
        ];
        for (family, ind, shift) in families {
            if ind == 0 || shift == 0 {
                return Err(SimError::Config(format!(
                    "{origin}: [{family}] needs instances in both in_distribution and object_shift"
                )));
            }
        }
        let s = &catalog.scene_shift;
        if s.table_rgba.is_empty() || s.wall_rgba.is_empty() || s.floor_rgba.is_empty() {
            return Err(SimError::Config(format!(
                "{origin}: [scene_shift] colour lists must not be empty"
            )));
        }
        if catalog.beans.count < 10 {
            return Err(SimError::Config(format!(
                "{origin}: beans.count = {} (pour needs at least 10)",
                catalog.beans.count
            )));
        }
        Ok(catalog)
    }

    /// Scene parameters of an episode: the environment's `base` scene, or for scene_shift a
    /// seeded perturbation of it.
    pub fn scene(&self, variant: Variant, base: &SceneParams, rng: &mut ChaCha8Rng) -> SceneParams {
        let mut p = base.clone();
        if variant != Variant::SceneShift {
            return p;
        }
        let s = &self.scene_shift;
        p.table_rgba = *s.table_rgba.choose(rng).unwrap();
        p.wall_rgba = *s.wall_rgba.choose(rng).unwrap();
        p.floor_rgba = *s.floor_rgba.choose(rng).unwrap();
        let tilt = axis_angle(random_unit(rng), rng.random_range(0.0..s.light_angle));
        p.light.dir = normalize(mul_vec(&tilt, normalize(p.light.dir)));
        let intensity = rng.random_range(s.light_intensity[0]..=s.light_intensity[1]);
        p.light.diffuse = std::array::from_fn(|_| {
            (intensity + rng.random_range(-s.light_tint..=s.light_tint)).clamp(0.05, 1.0)
        });
        for cam in [&mut p.high_camera, &mut p.low_camera] {
            jitter_camera(cam, s.camera_pos_jitter, s.camera_angle_jitter, rng);
        }
        p
    }

    /// Offset added to every object position of an episode (scene_shift only).
    pub fn layout_offset(&self, variant: Variant, rng: &mut ChaCha8Rng) -> Vec3 {
        if variant != Variant::SceneShift {
            return [0.0; 3];
        }
        let d = self.scene_shift.layout_offset;
        [rng.random_range(-d..=d), rng.random_range(-d..=d), 0.0]
    }

    /// Distractor objects for scene_shift: small static blocks and balls near the table's far
    /// edge and corners, away from where the tasks' objects go.
    pub fn distractors(&self, variant: Variant, rng: &mut ChaCha8Rng) -> String {
        if variant != Variant::SceneShift {
            return String::new();
        }
        let [lo, hi] = self.scene_shift.distractors;
        let n = rng.random_range(lo..=hi);
        let mut out = String::new();
        for k in 0..n {
            let x = rng.random_range(0.3..0.4);
            let y = rng.random_range(-0.3..0.3);
            let size = rng.random_range(0.015..0.03);
            let rgba: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.1..0.95));
            let shape = if rng.random_bool(0.5) {
                format!("type=\"box\" size=\"{size} {size} {size}\"")
            } else {
                format!("type=\"sphere\" size=\"{size}\"")
            };
            out += &format!(
                "\n    <geom name=\"distractor_{k}\" {shape} pos=\"{x} {y} {}\" rgba=\"{} {} {} 1\" contype=\"0\" conaffinity=\"0\"/>",
                TABLE_HEIGHT + size,
                rgba[0],
                rgba[1],
                rgba[2]
            );
        }
        out
    }
}

fn random_unit(rng: &mut ChaCha8Rng) -> Vec3 {
    normalize([
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0) + 1e-6,
    ])
}

/// Moves a camera by up to `pos` metres per axis and turns its view by up to `angle` radians.
fn jitter_camera(cam: &mut CameraPose, pos: f64, angle: f64, rng: &mut ChaCha8Rng) {
    for i in 0..3 {
        cam.pos[i] += rng.random_range(-pos..=pos);
    }
    let view: Vec3 = std::array::from_fn(|i| cam.target[i] - cam.pos[i]);
    let turned = mul_vec(&axis_angle(random_unit(rng), rng.random_range(0.0..=angle)), view);
    cam.target = std::array::from_fn(|i| cam.pos[i] + turned[i]);
}
