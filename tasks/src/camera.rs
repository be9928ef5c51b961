//! Offscreen rendering of the observation cameras.
//!
//! One MuJoCo renderer (an EGL context, tied to the thread that made it) draws the cameras one
//! after another. Shadows and multisampling are off in the scene's `<visual>` settings: with
//! MuJoCo's defaults a 96x96 image costs 10x more on a software rasteriser.

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use crate::error::{Result, SimError};
use crate::image::Image;
use crate::sim::Sim;

pub struct CameraRig {
    renderer: MjRenderer,
    cameras: Vec<(String, usize)>,
    width: usize,
    height: usize,
}

impl CameraRig {
    pub fn new(sim: &Sim, names: &[&str], width: usize, height: usize) -> Result<Self> {
        let cameras = names
            .iter()
            .map(|&n| Ok((n.to_string(), sim.id(MjtObjBase::mjOBJ_CAMERA, "camera", n)?)))
            .collect::<Result<Vec<_>>>()?;
        let renderer = MjRenderer::builder()
            .width(width as u32)
            .height(height as u32)
            .rgb(true)
            .depth(false)
            .build(sim.model())
            .map_err(|e| SimError::Renderer(format!("{e:?}")))?;
        Ok(CameraRig { renderer, cameras, width, height })
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.cameras.iter().map(|(n, _)| n.as_str())
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Renders every camera of the rig at the current state, in the rig's order.
    pub fn render(&mut self, sim: &mut Sim) -> Result<Vec<Image>> {
        let mut images = Vec::with_capacity(self.cameras.len());
        for &(_, id) in &self.cameras {
            self.renderer.set_camera(MjvCamera::new_fixed(id));
            self.renderer.sync_data(sim.data_mut()).map_err(|e| SimError::Renderer(format!("{e:?}")))?;
            self.renderer.render().map_err(|e| SimError::Renderer(format!("{e:?}")))?;
            let rgb = self.renderer.rgb_flat().ok_or_else(|| SimError::Renderer("RGB output disabled".into()))?;
            images.push(Image { width: self.width, height: self.height, rgb: rgb.to_vec() });
        }
        Ok(images)
    }
}
