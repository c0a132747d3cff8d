//! AdaLN (DiT, Peebles & Xie 2023): `AdaLN(h) = LN₀(h)·(1 + scale) + shift`, LN₀ without
//! affine, `(shift, scale)` produced from `silu(c)` by the block's `adaln` linear map.

use ttt_core::Matrix;
use ttt_core::norm::normalize_row;

use crate::error::{Error, Result};

/// `out_i = LN₀(h_i)·(1 + scale) + shift` for every row i.
///
/// # Shapes: h [n, D], shift [D], scale [D] → out [n, D] (reshaped as needed)
pub fn modulate_into(
    h: &Matrix,
    rows: std::ops::Range<usize>,
    shift: &[f32],
    scale: &[f32],
    eps: f32,
    out: &mut Matrix,
) -> Result<()> {
    let d = h.cols();
    if shift.len() != d || scale.len() != d || rows.end > h.rows() {
        return Err(Error::Input {
            field: "adaln",
            expected: format!("shift, scale [{d}] and rows within {}", h.rows()),
            got: format!(
                "shift [{}], scale [{}], rows {rows:?}",
                shift.len(),
                scale.len()
            ),
        });
    }
    let n = rows.len();
    if out.shape() != [n, d] {
        out.reset_zeros(n, d);
    }
    for (o, i) in rows.enumerate() {
        let dst = out.row_mut(o);
        normalize_row(h.row(i), dst, eps);
        for ((v, sh), sc) in dst.iter_mut().zip(shift).zip(scale) {
            *v = *v * (1.0 + sc) + sh;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modulate_is_ln_scale_shift() {
        let h = Matrix::from_vec(2, 4, vec![1.0, 2.0, 3.0, 6.0, 0.0, 0.0, 1.0, -1.0]).unwrap();
        let mut out = Matrix::default();
        let (shift, scale) = ([0.5, 0.0, -1.0, 2.0], [0.0, 1.0, -0.5, 0.25]);
        modulate_into(&h, 1..2, &shift, &scale, 1e-6, &mut out).unwrap();
        assert_eq!(out.shape(), [1, 4]);
        let x = [0.0f32, 0.0, 1.0, -1.0];
        let var = 0.5f32;
        for j in 0..4 {
            let want = x[j] / (var + 1e-6).sqrt() * (1.0 + scale[j]) + shift[j];
            assert!((out.at(0, j) - want).abs() < 1e-5);
        }
        assert!(modulate_into(&h, 0..3, &shift, &scale, 1e-6, &mut out).is_err());
        assert!(modulate_into(&h, 0..1, &shift[..3], &scale, 1e-6, &mut out).is_err());
    }
}
