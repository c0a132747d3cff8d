//! Camera images of an openpi observation into the policy's layout (docs/robots.md
//! "openpi clients"): uint8 CHW `(3, H, W)` or HWC `(H, W, 3)` in, HWC at the
//! checkpoint's size out; a copy when the size is already right, else a resize.
//!
//! The resize squashes (no padding, no crop) with a separable triangle filter whose
//! support widens by the shrink factor (bilinear when enlarging, antialiased when
//! shrinking, like Pillow's BILINEAR), in f64 with pixel centers at +0.5, rounded half
//! up at the end. tests/python/test_openpi_endpoint.py holds a numpy twin to it exactly.

/// The largest image side accepted from a client, pixels.
pub const MAX_INPUT_SIDE: usize = 2048;

/// How an image's bytes are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `(H, W, 3)`, numpy/PIL order, what the policy takes.
    Hwc,
    /// `(3, H, W)`, the openpi ALOHA convention.
    Chw,
}

/// One borrowed uint8 image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageIn<'a> {
    /// `3 × height × width` bytes in `layout`.
    pub data: &'a [u8],
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Byte order of the three axes.
    pub layout: Layout,
}

impl<'a> ImageIn<'a> {
    /// An image of `shape` over `data` (uint8, `data.len()` already checked against the
    /// shape): `(3, H, W)` is CHW, `(H, W, 3)` HWC; `(3, N, 3)` is refused as ambiguous.
    pub fn new(data: &'a [u8], shape: &[usize]) -> Result<Self, String> {
        let (height, width, layout) = match *shape {
            [3, _, 3] => {
                return Err(format!(
                    "shape {shape:?} is ambiguous (CHW or HWC); send an image wider than 3 pixels"
                ));
            }
            [3, h, w] => (h, w, Layout::Chw),
            [h, w, 3] => (h, w, Layout::Hwc),
            _ => {
                return Err(format!(
                    "shape {shape:?} is not an RGB image (3, H, W) or (H, W, 3)"
                ));
            }
        };
        let side = 1..=MAX_INPUT_SIDE;
        if !side.contains(&height) || !side.contains(&width) {
            return Err(format!(
                "image of {width}x{height} pixels: each side must be 1..={MAX_INPUT_SIDE}"
            ));
        }
        if data.len() != 3 * height * width {
            return Err(format!(
                "{} bytes for an image of shape {shape:?}",
                data.len()
            ));
        }
        Ok(Self {
            data,
            height,
            width,
            layout,
        })
    }

    fn px(&self, y: usize, x: usize, c: usize) -> u8 {
        match self.layout {
            Layout::Hwc => self.data[(y * self.width + x) * 3 + c],
            Layout::Chw => self.data[(c * self.height + y) * self.width + x],
        }
    }

    /// Whether the image is already HWC of `height × width` (then it needs no conversion).
    pub fn is_hwc(&self, height: usize, width: usize) -> bool {
        self.layout == Layout::Hwc && (self.height, self.width) == (height, width)
    }

    /// Writes the image as HWC of `height × width` into `out` (`3 × height × width`
    /// bytes); `scratch` holds the resize's intermediate rows between calls.
    pub fn write_hwc(&self, height: usize, width: usize, out: &mut [u8], scratch: &mut Vec<f64>) {
        if (self.height, self.width) == (height, width) {
            match self.layout {
                Layout::Hwc => out.copy_from_slice(self.data),
                Layout::Chw => interleave(self.data, out, height * width),
            }
            return;
        }
        self.resize(height, width, out, scratch);
    }

    fn resize(&self, height: usize, width: usize, out: &mut [u8], tmp: &mut Vec<f64>) {
        let xs = taps(self.width, width);
        let ys = taps(self.height, height);
        // Rows first: every input row to the output width.
        tmp.clear();
        tmp.resize(self.height * width * 3, 0.0);
        for y in 0..self.height {
            for (ox, (start, w)) in xs.iter().enumerate() {
                for c in 0..3 {
                    let mut acc = 0.0;
                    for (k, wk) in w.iter().enumerate() {
                        acc += wk * f64::from(self.px(y, start + k, c));
                    }
                    tmp[(y * width + ox) * 3 + c] = acc;
                }
            }
        }
        for (oy, (start, w)) in ys.iter().enumerate() {
            for ox in 0..width {
                for c in 0..3 {
                    let mut acc = 0.0;
                    for (k, wk) in w.iter().enumerate() {
                        acc += wk * tmp[((start + k) * width + ox) * 3 + c];
                    }
                    out[(oy * width + ox) * 3 + c] = (acc + 0.5).floor().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

/// Planes `r g b` (each `plane` bytes, in `chw`) into pixels `rgb rgb ...` in `out`: 16
/// pixels a block, which LLVM turns into shuffles (4x faster than pixel by pixel here:
/// 15 µs for a 224 × 224 camera).
fn interleave(chw: &[u8], out: &mut [u8], plane: usize) {
    const N: usize = 16;
    let (r, rest) = chw.split_at(plane);
    let (g, b) = rest.split_at(plane);
    let blocks = out
        .chunks_exact_mut(3 * N)
        .zip(r.chunks_exact(N))
        .zip(g.chunks_exact(N).zip(b.chunks_exact(N)));
    for ((o, r), (g, b)) in blocks {
        let mut t = [0u8; 3 * N];
        for i in 0..N {
            t[3 * i] = r[i];
            t[3 * i + 1] = g[i];
            t[3 * i + 2] = b[i];
        }
        o.copy_from_slice(&t);
    }
    let done = plane / N * N;
    let tail = out[3 * done..].chunks_exact_mut(3).zip(&r[done..]);
    for ((px, r), (g, b)) in tail.zip(g[done..].iter().zip(&b[done..])) {
        px.copy_from_slice(&[*r, *g, *b]);
    }
}

/// Per output index: the first input index and the normalized weights of the inputs
/// from there (a triangle of radius `max(1, n_in / n_out)` input pixels).
pub fn taps(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = n_in as f64 / n_out as f64;
    let support = scale.max(1.0);
    (0..n_out)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            let lo = (center - support).floor().max(0.0) as usize;
            let hi = ((center + support).ceil() as usize).min(n_in);
            let mut w: Vec<f64> = (lo..hi)
                .map(|j| (1.0 - ((j as f64 + 0.5 - center) / support).abs()).max(0.0))
                .collect();
            let sum: f64 = w.iter().sum();
            for v in &mut w {
                *v /= sum;
            }
            (lo, w)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chw_and_hwc_of_the_right_size_are_copied_exactly() {
        // 5 × 7 = 35 pixels: two blocks of 16 and a tail of 3.
        let (h, w) = (5, 7);
        let hwc: Vec<u8> = (0..105).collect();
        // The same image, planes first.
        let mut chw = vec![0u8; 105];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    chw[(c * h + y) * w + x] = hwc[(y * w + x) * 3 + c];
                }
            }
        }
        let mut scratch = Vec::new();
        for (data, shape) in [(&hwc, [h, w, 3]), (&chw, [3, h, w])] {
            let img = ImageIn::new(data, &shape).unwrap();
            let mut out = vec![0u8; 105];
            img.write_hwc(h, w, &mut out, &mut scratch);
            assert_eq!(out, hwc, "{shape:?}");
        }
    }

    #[test]
    fn shapes_that_are_not_images_are_refused() {
        for shape in [
            &[3, 4][..],
            &[4, 4, 4],
            &[3, 5, 3],
            &[1, 3, 4, 4],
            &[0, 4, 3],
        ] {
            let n = shape.iter().product();
            assert!(ImageIn::new(&vec![0; n], shape).is_err(), "{shape:?}");
        }
        assert!(ImageIn::new(&[0; 3], &[3, 2, 2]).is_err(), "short data");
        assert!(ImageIn::new(&[0; 12], &[3, 1, 4096]).is_err(), "too wide");
    }

    #[test]
    fn a_resize_keeps_a_flat_image_flat_and_weights_sum_to_one() {
        let img = vec![77u8; 3 * 30 * 40];
        let i = ImageIn::new(&img, &[30, 40, 3]).unwrap();
        let mut out = vec![0u8; 3 * 24 * 24];
        i.write_hwc(24, 24, &mut out, &mut Vec::new());
        assert!(out.iter().all(|v| *v == 77));
        for (n_in, n_out) in [(40, 24), (224, 24), (5, 24), (1, 3)] {
            for (_, w) in taps(n_in, n_out) {
                assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            }
        }
        // Enlarging a 1-pixel image repeats it.
        let one = ImageIn::new(&[10, 20, 30], &[1, 1, 3]).unwrap();
        let mut out = vec![0u8; 12];
        one.write_hwc(2, 2, &mut out, &mut Vec::new());
        assert_eq!(out, [10, 20, 30].repeat(4));
    }
}
