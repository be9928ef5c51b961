//! RGB images as observations carry them, and PNG output for people to look at.

use std::io::BufWriter;
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    /// Row-major RGB8, top row first.
    pub rgb: Vec<u8>,
}

impl Image {
    pub fn new(width: usize, height: usize) -> Self {
        Image { width, height, rgb: vec![0; width * height * 3] }
    }

    /// The image as the policies take it, CHW f32 in [0, 1].
    pub fn to_chw(&self) -> Vec<f32> {
        let mut v = vec![0f32; 3 * self.width * self.height];
        self.write_chw(&mut v);
        v
    }

    /// [`Self::to_chw`] written into `dst`.
    pub fn write_chw(&self, dst: &mut [f32]) {
        let plane = self.width * self.height;
        for (p, px) in self.rgb.chunks_exact(3).enumerate() {
            for c in 0..3 {
                dst[c * plane + p] = px[c] as f32 / 255.0;
            }
        }
    }

    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = 3 * (y * self.width + x);
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// Copies `other` into this image with its top-left corner at (x, y).
    pub fn blit(&mut self, other: &Image, x: usize, y: usize) {
        for row in 0..other.height.min(self.height.saturating_sub(y)) {
            let w = other.width.min(self.width.saturating_sub(x));
            let src = &other.rgb[3 * row * other.width..3 * (row * other.width + w)];
            let dst0 = 3 * ((y + row) * self.width + x);
            self.rgb[dst0..dst0 + 3 * w].copy_from_slice(src);
        }
    }

    /// A grid of equally sized tiles, `rows[i]` left to right, with a 4-pixel gutter.
    pub fn grid(rows: &[Vec<Image>]) -> Image {
        const GUTTER: usize = 4;
        let tile_w = rows.iter().flatten().map(|i| i.width).max().unwrap_or(0);
        let tile_h = rows.iter().flatten().map(|i| i.height).max().unwrap_or(0);
        let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
        let mut out = Image::new(
            cols * tile_w + (cols + 1) * GUTTER,
            rows.len() * tile_h + (rows.len() + 1) * GUTTER,
        );
        out.rgb.fill(255);
        for (r, row) in rows.iter().enumerate() {
            for (c, tile) in row.iter().enumerate() {
                out.blit(tile, GUTTER + c * (tile_w + GUTTER), GUTTER + r * (tile_h + GUTTER));
            }
        }
        out
    }

    /// Writes a PNG through a temporary file and a rename, so a crash never leaves half a file.
    pub fn save_png(&self, path: &Path) -> std::io::Result<()> {
        let tmp = path.with_extension("png.tmp");
        {
            let file = std::fs::File::create(&tmp)?;
            let mut encoder =
                png::Encoder::new(BufWriter::new(file), self.width as u32, self.height as u32);
            encoder.set_color(png::ColorType::Rgb);
            encoder.set_depth(png::BitDepth::Eight);
            let mut writer = encoder.write_header().map_err(std::io::Error::other)?;
            writer.write_image_data(&self.rgb).map_err(std::io::Error::other)?;
            writer.finish().map_err(std::io::Error::other)?;
        }
        std::fs::rename(&tmp, path)
    }

    /// Per-channel standard deviation summed: near zero for a blank (uniform) image.
    pub fn contrast(&self) -> f64 {
        let n = (self.width * self.height) as f64;
        (0..3)
            .map(|c| {
                let vals = self.rgb.iter().skip(c).step_by(3).map(|&v| v as f64);
                let mean = vals.clone().sum::<f64>() / n;
                (vals.map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt()
            })
            .sum()
    }
}
