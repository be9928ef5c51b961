//! Object families made of primitive geoms, as MJCF. Each instance is a plain serde struct so
//! that the variants' object sets live in `configs/tasks/variants.toml`.
//!
//! Objects collide with the world and the arms (contype 1, conaffinity 1, plus 2 for the arms'
//! contype). Hollow objects (containers, bowls) are walls arranged around an open top.

use serde::{Deserialize, Serialize};

use crate::rotation::Vec3;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    /// Round cross-section.
    Round,
    /// Square cross-section.
    Square,
}

fn rgba(c: [f32; 4]) -> String {
    format!("{} {} {} {}", c[0], c[1], c[2], c[3])
}

/// A solid cup (a mug's body), grasped around its side.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cup {
    pub name: String,
    pub profile: Profile,
    /// Radius (round) or half width (square), metres.
    pub radius: f64,
    pub half_height: f64,
    pub mass: f64,
    pub rgba: [f32; 4],
}

impl Cup {
    pub fn mjcf(&self, body: &str, pos: Vec3, yaw: f64) -> String {
        let (r, h) = (self.radius, self.half_height);
        let shape = match self.profile {
            Profile::Round => format!("type=\"cylinder\" size=\"{r} {h}\""),
            Profile::Square => format!("type=\"box\" size=\"{r} {r} {h}\""),
        };
        let hole = match self.profile {
            Profile::Round => format!("type=\"cylinder\" size=\"{} 0.001\"", 0.8 * r),
            Profile::Square => format!("type=\"box\" size=\"{0} {0} 0.001\"", 0.8 * r),
        };
        format!(
            r#"
    <body name="{body}" pos="{} {} {}" euler="0 0 {yaw}">
      <freejoint/>
      <geom name="{body}" {shape} mass="{}" rgba="{}" condim="4" friction="1.2 0.02 0.001"/>
      <geom {hole} pos="0 0 {}" rgba="0.12 0.1 0.08 1" contype="0" conaffinity="0" mass="0"/>
      <geom type="box" size="0.008 0.008 {}" pos="{} 0 0" rgba="{}" contype="0" conaffinity="0" mass="0"/>
    </body>"#,
            pos[0],
            pos[1],
            pos[2],
            self.mass,
            rgba(self.rgba),
            h + 0.0005,
            0.55 * h,
            r + 0.008,
            rgba(self.rgba),
        )
    }
}

/// Wall geoms of an open vessel around the body origin: a floor and `n` walls in a ring
/// (round) or four walls (square), all `wall` thick, `height` tall.
fn vessel_geoms(
    profile: Profile,
    radius: f64,
    height: f64,
    wall: f64,
    color: &str,
    friction: &str,
) -> String {
    let mut out = String::new();
    let hw = wall / 2.0;
    let hh = height / 2.0;
    match profile {
        Profile::Round => {
            out += &format!(
                "\n      <geom type=\"cylinder\" size=\"{radius} {hw}\" pos=\"0 0 {hw}\" rgba=\"{color}\" friction=\"{friction}\"/>"
            );
            let n = 16;
            let seg = std::f64::consts::PI * radius / n as f64 * 1.1;
            for k in 0..n {
                let a = k as f64 * std::f64::consts::TAU / n as f64;
                let (x, y) = ((radius - hw) * a.cos(), (radius - hw) * a.sin());
                out += &format!(
                    "\n      <geom type=\"box\" size=\"{hw} {seg} {hh}\" pos=\"{x} {y} {hh}\" euler=\"0 0 {a}\" rgba=\"{color}\" friction=\"{friction}\"/>"
                );
            }
        }
        Profile::Square => {
            out += &format!(
                "\n      <geom type=\"box\" size=\"{radius} {radius} {hw}\" pos=\"0 0 {hw}\" rgba=\"{color}\" friction=\"{friction}\"/>"
            );
            for (x, y, sx, sy) in [
                (radius - hw, 0.0, hw, radius),
                (-(radius - hw), 0.0, hw, radius),
                (0.0, radius - hw, radius, hw),
                (0.0, -(radius - hw), radius, hw),
            ] {
                out += &format!(
                    "\n      <geom type=\"box\" size=\"{sx} {sy} {hh}\" pos=\"{x} {y} {hh}\" rgba=\"{color}\" friction=\"{friction}\"/>"
                );
            }
        }
    }
    out
}

/// An open vessel: the container that is poured from, or the bowl poured or stirred into.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vessel {
    pub name: String,
    pub profile: Profile,
    /// Outer radius or half width, metres.
    pub radius: f64,
    pub height: f64,
    pub wall: f64,
    pub mass: f64,
    pub rgba: [f32; 4],
}

impl Vessel {
    /// A free vessel (`movable`) or one fixed to the table.
    pub fn mjcf(&self, body: &str, pos: Vec3, movable: bool) -> String {
        let joint = if movable { "\n      <freejoint/>" } else { "" };
        let inertial = format!(
            "\n      <inertial pos=\"0 0 {}\" mass=\"{}\" diaginertia=\"{i} {i} {i}\"/>",
            self.height / 3.0,
            self.mass,
            i = self.mass * self.radius * self.radius / 2.0
        );
        format!(
            "\n    <body name=\"{body}\" pos=\"{} {} {}\">{joint}{inertial}{}\n    </body>",
            pos[0],
            pos[1],
            pos[2],
            vessel_geoms(
                self.profile,
                self.radius,
                self.height,
                self.wall,
                &rgba(self.rgba),
                "1.2 0.02 0.001"
            )
        )
    }

    /// Inner radius (or half width) of the opening.
    pub fn inner(&self) -> f64 {
        self.radius - self.wall
    }

    /// Whether a point given relative to the vessel's base centre (in the vessel's frame) lies
    /// inside it: within the walls and between the floor and the rim.
    pub fn contains(&self, local: Vec3) -> bool {
        let inside = match self.profile {
            Profile::Round => (local[0] * local[0] + local[1] * local[1]).sqrt() < self.inner(),
            Profile::Square => local[0].abs() < self.inner() && local[1].abs() < self.inner(),
        };
        inside && local[2] > 0.0 && local[2] < self.height
    }
}

/// A frying pan: a shallow round dish with a straight handle at rim height.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pan {
    pub name: String,
    pub radius: f64,
    pub depth: f64,
    pub handle_length: f64,
    /// Half width of the square handle section.
    pub handle_half_width: f64,
    pub mass: f64,
    pub rgba: [f32; 4],
    pub handle_rgba: [f32; 4],
}

impl Pan {
    /// The handle's centre, in the pan's frame (the handle points along +x).
    pub fn handle_centre(&self) -> Vec3 {
        [self.radius + self.handle_length / 2.0, 0.0, self.depth - self.handle_half_width]
    }

    pub fn mjcf(&self, body: &str, pos: Vec3, yaw: f64) -> String {
        let h = self.handle_centre();
        let hw = self.handle_half_width;
        let dish = vessel_geoms(
            Profile::Round,
            self.radius,
            self.depth,
            0.008,
            &rgba(self.rgba),
            "0.8 0.02 0.001",
        );
        let (i, iz) = (
            self.mass * self.radius * self.radius / 4.0,
            self.mass * self.radius * self.radius / 2.0,
        );
        format!(
            r#"
    <body name="{body}" pos="{} {} {}" euler="0 0 {yaw}">
      <freejoint/>
      <inertial pos="0 0 {}" mass="{}" diaginertia="{i} {i} {iz}"/>{dish}
      <geom name="{body}_handle" type="box" size="{} {hw} {hw}" pos="{} {} {}" rgba="{}" condim="4" friction="1.3 0.02 0.001"/>
    </body>"#,
            pos[0],
            pos[1],
            pos[2],
            self.depth / 3.0,
            self.mass,
            self.handle_length / 2.0,
            h[0],
            h[1],
            h[2],
            rgba(self.handle_rgba),
        )
    }
}

/// A dish rack fixed on the table: a low platform with rails; the pan is set on it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rack {
    pub name: String,
    pub half_size: [f64; 2],
    pub height: f64,
    pub rgba: [f32; 4],
}

impl Rack {
    pub fn mjcf(&self, body: &str, pos: Vec3) -> String {
        let [hx, hy] = self.half_size;
        let hz = self.height / 2.0;
        let mut legs = String::new();
        for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
            legs += &format!(
                "\n      <geom type=\"box\" size=\"0.008 0.008 {hz}\" pos=\"{} {} {hz}\" rgba=\"{}\"/>",
                sx * (hx - 0.008),
                sy * (hy - 0.008),
                rgba(self.rgba)
            );
        }
        format!(
            r#"
    <body name="{body}" pos="{} {} {}">
      <geom name="{body}_top" type="box" size="{hx} {hy} 0.004" pos="0 0 {}" rgba="{}" friction="1 0.02 0.001"/>{legs}
    </body>"#,
            pos[0],
            pos[1],
            pos[2],
            self.height + 0.004,
            rgba(self.rgba),
        )
    }

    /// Height of the rack's top surface above its base.
    pub fn top(&self) -> f64 {
        self.height + 0.008
    }
}

/// A spoon standing upright in a holder: a thin handle with a flat head at its lower end.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spoon {
    pub name: String,
    pub length: f64,
    /// Radius of the handle.
    pub radius: f64,
    pub head_half_size: [f64; 2],
    pub mass: f64,
    pub rgba: [f32; 4],
}

impl Spoon {
    /// The spoon's body origin is its tip (the end of the head); the handle runs along body +z
    /// and the flat head spans body x. `quat` (w, x, y, z) orients the body.
    pub fn mjcf(&self, body: &str, pos: Vec3, quat: [f64; 4]) -> String {
        let [hx, hy] = self.head_half_size;
        format!(
            r#"
    <body name="{body}" pos="{} {} {}" quat="{} {} {} {}">
      <freejoint/>
      <geom name="{body}_head" type="box" size="{hx} {hy} 0.004" pos="0 0 {}" euler="1.5707963 0 0" rgba="{c}" mass="{}"/>
      <geom name="{body}_handle" type="capsule" fromto="0 0 {} 0 0 {}" size="{}" rgba="{c}" mass="{}" condim="4" friction="1.5 0.02 0.001"/>
      <site name="{body}_tip" pos="0 0 0.005" size="0.004"/>
    </body>"#,
            pos[0],
            pos[1],
            pos[2],
            quat[0],
            quat[1],
            quat[2],
            quat[3],
            hy,
            self.mass * 0.3,
            2.0 * hy,
            self.length,
            self.radius,
            self.mass * 0.7,
            c = rgba(self.rgba),
        )
    }
}
