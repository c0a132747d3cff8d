//! Multi-head softmax attention (docs/model.md, Conventions): heads own contiguous column
//! blocks, scale 1/√d, softmax over keys, heads concatenated, then `o_proj`.
//! Cross-attention keys/values are computed once ([`Attention::kv`]) and reused.

use faer::Accum;
use faer::reborrow::ReborrowMut;

use crate::error::{Error, Result};
use crate::linear::Linear;
use crate::tensor::{Matrix, gemm};
use crate::weights::Weights;

/// Softmax of one row in place (max-subtracted).
#[inline]
pub fn softmax_row(row: &mut [f32]) {
    let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0;
    for v in row.iter_mut() {
        *v = (*v - m).exp();
        s += *v;
    }
    let inv = 1.0 / s;
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// Reusable buffers of [`attend_into`].
#[derive(Debug, Clone, Default)]
pub struct AttnScratch {
    scores: Matrix,
}

/// `softmax(q_h k_hᵀ / √d) v_h` per head, written into `out` (no output projection).
/// The `m` keys may be split in two blocks (`k1, v1` then `k2, v2`, e.g. a KV cache and
/// the step's own tokens); pass empty matrices (`[0, D]`) for an absent block.
///
/// # Shapes: q [n, D], k1/v1 [m1, D], k2/v2 [m2, D], m1 + m2 ≥ 1 → out [n, D]
#[allow(clippy::too_many_arguments)]
pub fn attend_into(
    q: &Matrix,
    k1: &Matrix,
    v1: &Matrix,
    k2: &Matrix,
    v2: &Matrix,
    n_heads: usize,
    out: &mut Matrix,
    scratch: &mut AttnScratch,
) -> Result<()> {
    let (n, dm) = (q.rows(), q.cols());
    let (m1, m2) = (k1.rows(), k2.rows());
    let ok = |m: &Matrix, rows: usize| m.shape() == [rows, dm];
    if n_heads == 0
        || dm % n_heads != 0
        || !ok(v1, m1)
        || !ok(v2, m2)
        || k1.cols() != dm
        || k2.cols() != dm
        || m1 + m2 == 0
    {
        return Err(Error::Shape {
            op: "attention".into(),
            expected: format!(
                "q [n, D], k/v [m, D] with m ≥ 1 and D divisible by n_heads = {n_heads}"
            ),
            got: format!(
                "q {:?}, k1 {:?}, v1 {:?}, k2 {:?}, v2 {:?}",
                q.shape(),
                k1.shape(),
                v1.shape(),
                k2.shape(),
                v2.shape()
            ),
        });
    }
    let d = dm / n_heads;
    let scale = 1.0 / (d as f32).sqrt();
    if out.shape() != [n, dm] {
        out.reset_zeros(n, dm);
    }
    let m = m1 + m2;
    if scratch.scores.shape() != [n, m] {
        scratch.scores.reset_zeros(n, m);
    }
    for h in 0..n_heads {
        let c = h * d;
        let qh = q.cols_view(c, d);
        {
            let mut s = scratch.scores.as_mut();
            if m1 > 0 {
                gemm(
                    s.rb_mut().subcols_mut(0, m1),
                    Accum::Replace,
                    qh,
                    k1.cols_view(c, d).transpose(),
                    scale,
                );
            }
            if m2 > 0 {
                gemm(
                    s.subcols_mut(m1, m2),
                    Accum::Replace,
                    qh,
                    k2.cols_view(c, d).transpose(),
                    scale,
                );
            }
        }
        for i in 0..n {
            softmax_row(scratch.scores.row_mut(i));
        }
        let s = scratch.scores.as_ref();
        let mut o = out.as_mut().subcols_mut(c, d);
        if m1 > 0 {
            gemm(
                o.rb_mut(),
                Accum::Replace,
                s.subcols(0, m1),
                v1.cols_view(c, d),
                1.0,
            );
        }
        if m2 > 0 {
            let acc = if m1 > 0 { Accum::Add } else { Accum::Replace };
            gemm(o, acc, s.subcols(m1, m2), v2.cols_view(c, d), 1.0);
        }
    }
    Ok(())
}

/// Keys and values of a context, computed once and reused (cross-attention to VL tokens).
#[derive(Debug, Clone)]
pub struct KvCache {
    /// Keys `[m, D]`.
    pub k: Matrix,
    /// Values `[m, D]`.
    pub v: Matrix,
}

/// Multi-head attention with `q_proj, k_proj, v_proj, o_proj`.
#[derive(Debug, Clone)]
pub struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    n_heads: usize,
}

impl Attention {
    /// From four projections (`[D, D]` queries/output, `[D, D_kv]` keys/values).
    pub fn new(
        q_proj: Linear,
        k_proj: Linear,
        v_proj: Linear,
        o_proj: Linear,
        n_heads: usize,
    ) -> Result<Self> {
        let dm = q_proj.out_dim();
        if n_heads == 0 || dm % n_heads != 0 {
            return Err(Error::Config(format!(
                "attention width {dm} not divisible by n_heads {n_heads}"
            )));
        }
        if k_proj.out_dim() != dm
            || v_proj.out_dim() != dm
            || o_proj.in_dim() != dm
            || k_proj.in_dim() != v_proj.in_dim()
        {
            return Err(Error::Shape {
                op: "Attention::new".into(),
                expected: format!("k/v/o projections of width {dm}"),
                got: format!(
                    "k [{}, {}], v [{}, {}], o [{}, {}]",
                    k_proj.out_dim(),
                    k_proj.in_dim(),
                    v_proj.out_dim(),
                    v_proj.in_dim(),
                    o_proj.out_dim(),
                    o_proj.in_dim()
                ),
            });
        }
        Ok(Self {
            q_proj,
            k_proj,
            v_proj,
            o_proj,
            n_heads,
        })
    }

    /// Loads `{q,k,v,o}_proj.{weight[,bias]}`: queries from width `d_model`, keys/values
    /// from width `d_kv` (= `d_model` for self-attention).
    pub fn load(
        w: &Weights,
        d_model: usize,
        d_kv: usize,
        n_heads: usize,
        bias: bool,
    ) -> Result<Self> {
        Self::new(
            Linear::load(&w.pp("q_proj"), d_model, d_model, bias)?,
            Linear::load(&w.pp("k_proj"), d_kv, d_model, bias)?,
            Linear::load(&w.pp("v_proj"), d_kv, d_model, bias)?,
            Linear::load(&w.pp("o_proj"), d_model, d_model, bias)?,
            n_heads,
        )
    }

    /// Number of heads.
    pub fn n_heads(&self) -> usize {
        self.n_heads
    }

    /// Keys and values of `ctx`, to reuse across evaluations.
    ///
    /// # Shapes: ctx [m, D_kv] → k, v [m, D]
    pub fn kv(&self, ctx: &Matrix) -> Result<KvCache> {
        Ok(KvCache {
            k: self.k_proj.forward(ctx)?,
            v: self.v_proj.forward(ctx)?,
        })
    }

    /// Attention of `x`'s queries to cached keys/values.
    ///
    /// # Shapes: x [n, D], kv [m, D] → [n, D]
    pub fn forward_cross(&self, x: &Matrix, kv: &KvCache) -> Result<Matrix> {
        let q = self.q_proj.forward(x)?;
        let mut out = Matrix::zeros(q.rows(), q.cols());
        let empty = Matrix::zeros(0, q.cols());
        attend_into(
            &q,
            &kv.k,
            &kv.v,
            &empty,
            &empty,
            self.n_heads,
            &mut out,
            &mut AttnScratch::default(),
        )?;
        self.o_proj.forward(&out)
    }

    /// Self-attention over all tokens of `x` (no mask).
    ///
    /// # Shapes: x [n, D] → [n, D]
    pub fn forward_self(&self, x: &Matrix) -> Result<Matrix> {
        let kv = self.kv(x)?;
        self.forward_cross(x, &kv)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lin(name: &str, o: usize, i: usize, seed: f32) -> Linear {
        let w = Matrix::from_fn(o, i, |a, b| {
            ((a * 7 + b * 3) as f32 * 0.37 + seed).sin() * 0.5
        });
        Linear::new(name, w, Some(vec![0.1 * seed; o])).unwrap()
    }

    /// Naive attention: loops over heads, queries, keys.
    fn naive(q: &Matrix, k: &Matrix, v: &Matrix, nh: usize) -> Matrix {
        let d = q.cols() / nh;
        let mut out = Matrix::zeros(q.rows(), q.cols());
        for h in 0..nh {
            for i in 0..q.rows() {
                let mut s: Vec<f64> = (0..k.rows())
                    .map(|j| {
                        (0..d)
                            .map(|c| (q.at(i, h * d + c) * k.at(j, h * d + c)) as f64)
                            .sum::<f64>()
                            / (d as f64).sqrt()
                    })
                    .collect();
                let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s
                    .iter_mut()
                    .map(|x| {
                        *x = (*x - mx).exp();
                        *x
                    })
                    .sum();
                for c in 0..d {
                    let val: f64 = (0..k.rows())
                        .map(|j| s[j] / z * v.at(j, h * d + c) as f64)
                        .sum();
                    out.row_mut(i)[h * d + c] = val as f32;
                }
            }
        }
        out
    }

    #[test]
    fn self_and_cross_match_naive() {
        let (dm, nh) = (8, 2);
        let att = Attention::new(
            lin("q", dm, dm, 1.0),
            lin("k", dm, 6, 2.0),
            lin("v", dm, 6, 3.0),
            lin("o", dm, dm, 4.0),
            nh,
        )
        .unwrap();
        let x = Matrix::from_fn(3, dm, |i, j| ((i * dm + j) as f32 * 0.11).cos());
        let ctx = Matrix::from_fn(5, 6, |i, j| ((i * 6 + j) as f32 * 0.23).sin());
        let kv = att.kv(&ctx).unwrap();
        let got = att.forward_cross(&x, &kv).unwrap();
        let q = att.q_proj.forward(&x).unwrap();
        let want = att.o_proj.forward(&naive(&q, &kv.k, &kv.v, nh)).unwrap();
        assert!(got.max_abs_diff(&want).unwrap() < 1e-5);
        assert!(att.forward_self(&x).is_err()); // x has width 8, k/v expect 6
        assert!(att.forward_cross(&Matrix::zeros(2, 5), &kv).is_err());
    }

    #[test]
    fn split_key_blocks_equal_concatenated_keys() {
        let (dm, nh) = (6, 3);
        let q = Matrix::from_fn(2, dm, |i, j| ((i + j) as f32 * 0.3).sin());
        let k = Matrix::from_fn(5, dm, |i, j| ((i * 2 + j) as f32 * 0.7).cos());
        let v = Matrix::from_fn(5, dm, |i, j| (i as f32) - (j as f32) * 0.2);
        let take =
            |m: &Matrix, a: usize, b: usize| Matrix::from_fn(b - a, dm, |i, j| m.at(a + i, j));
        let mut out = Matrix::default();
        let mut sc = AttnScratch::default();
        attend_into(
            &q,
            &take(&k, 0, 3),
            &take(&v, 0, 3),
            &take(&k, 3, 5),
            &take(&v, 3, 5),
            nh,
            &mut out,
            &mut sc,
        )
        .unwrap();
        assert!(out.max_abs_diff(&naive(&q, &k, &v, nh)).unwrap() < 1e-5);
        let e = Matrix::zeros(0, dm);
        assert!(attend_into(&q, &e, &e, &e, &e, nh, &mut out, &mut sc).is_err());
    }
}
