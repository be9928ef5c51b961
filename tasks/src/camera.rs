//! Offscreen rendering of the observation cameras.
//!
//! One MuJoCo renderer (an EGL context, tied to the thread that made it) draws the cameras one
//! after another. Shadows and multisampling are off in the scene's `<visual>` settings: with
//! MuJoCo's defaults a 96x96 image costs 10x more on a software rasteriser.

use std::mem::ManuallyDrop;
use std::sync::{Mutex, MutexGuard};

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use crate::error::{Result, SimError};
use crate::image::Image;
use crate::sim::Data;

/// Held by every GL call of the process: making, drawing with and dropping a renderer.
///
/// Mesa 22.3's llvmpipe (Debian 12's software renderer) crashed with two contexts drawing at
/// once on different threads: two crashes on one VM in a day (the latest in an eval with a worker
/// per core), both at the same instruction (swrast_dri.so+0x6e00dc), which walks the resources a
/// context's queued scene references and read a scene pointer that was garbage. The latest ran
/// with rasterizer threads off (`LP_NUM_THREADS=0`), so what raced was the other context's
/// thread. The lock's price: drawing is most of a demonstration's time, so two workers record
/// 1.6x slower (24 pick_cup demos at 64 px, `tenma demos`, one after another on the 2-core VM:
/// 18.7-20.6 s without it, 30.7-31.3 s with it; locking only `render`, not the scene update, cost
/// the same: 31.4 and 34.1 s). So demonstrations are recorded in one process per worker
/// (`harness::workers::Recorder`), each with its own GL state: 12 pick_cup demos at 64 px took 8.1 s
/// that way against 15.5 s on two threads of one process, the files byte for byte the same.
static GL: Mutex<()> = Mutex::new(());

fn gl_lock() -> MutexGuard<'static, ()> {
    // A panic in another thread's draw must not stop this one from drawing.
    GL.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

pub struct CameraRig {
    /// Dropped in `Drop` under the GL lock.
    renderer: ManuallyDrop<MjRenderer>,
    cameras: Vec<(String, usize)>,
    width: usize,
    height: usize,
}

impl CameraRig {
    /// A renderer for `model`'s cameras `names`, which any data of a model with those cameras
    /// can be drawn with (the bimanual scene, or a pretraining embodiment's).
    pub fn new(model: &MjModel, names: &[&str], width: usize, height: usize) -> Result<Self> {
        let cameras = names
            .iter()
            .map(|&n| {
                let id = model.name_to_id(MjtObjBase::mjOBJ_CAMERA, n).ok_or_else(|| {
                    SimError::MissingElement { kind: "camera", name: n.to_string() }
                })?;
                Ok((n.to_string(), id))
            })
            .collect::<Result<Vec<_>>>()?;
        let renderer = {
            let _gl = gl_lock();
            MjRenderer::builder()
                .width(width as u32)
                .height(height as u32)
                .rgb(true)
                .depth(false)
                .build(model)
                .map_err(|e| SimError::Renderer(format!("{e:?}")))?
        };
        Ok(CameraRig { renderer: ManuallyDrop::new(renderer), cameras, width, height })
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.cameras.iter().map(|(n, _)| n.as_str())
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Renders every camera of the rig at the current state, in the rig's order.
    pub fn render(&mut self, data: &mut Data) -> Result<Vec<Image>> {
        let mut images = Vec::with_capacity(self.cameras.len());
        let _gl = gl_lock();
        for &(_, id) in &self.cameras {
            self.renderer.set_camera(MjvCamera::new_fixed(id));
            self.renderer.sync_data(data).map_err(|e| SimError::Renderer(format!("{e:?}")))?;
            self.renderer.render().map_err(|e| SimError::Renderer(format!("{e:?}")))?;
            let rgb = self
                .renderer
                .rgb_flat()
                .ok_or_else(|| SimError::Renderer("RGB output disabled".into()))?;
            images.push(Image { width: self.width, height: self.height, rgb: rgb.to_vec() });
        }
        Ok(images)
    }
}

impl Drop for CameraRig {
    fn drop(&mut self) {
        let _gl = gl_lock();
        // SAFETY: dropped once, here; the rig is not used afterwards.
        unsafe { ManuallyDrop::drop(&mut self.renderer) };
    }
}
