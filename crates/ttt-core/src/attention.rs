//! Multi-head softmax attention (docs/model.md, Conventions): heads own contiguous column
//! blocks, scale 1/√d, softmax over keys, heads concatenated, then `o_proj`.
//! Cross-attention keys/values are computed once ([`Attention::kv`]) and reused.

use faer::Accum;

use crate::error::{Error, Result};
use crate::linear::Linear;
use crate::tensor::{Matrix, gemm};
use crate::weights::Weights;

/// Softmax of one row in place (max-subtracted; [`crate::kernels::softmax_inplace`]).
#[inline]
pub fn softmax_row(row: &mut [f32]) {
    crate::kernels::softmax_inplace(row)
}

/// Reusable buffers of [`attend_into`].
#[derive(Debug, Clone, Default)]
pub struct AttnScratch {
    scores: Matrix,
}

/// Keys and values of a context in the layout the products read: keys transposed
/// `Kᵀ [D, m]` (head h = rows `h·d ..`), values head-major `[nh · m, d]` (head h = rows
/// `h·m ..`). Both are then row-contiguous right-hand sides with no 2–4 KiB row stride
/// ([`crate::kernels`]). Computed once and reused (cross-attention to the VL tokens).
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    kt: Matrix,
    vh: Matrix,
    n_heads: usize,
    len: usize,
}

impl KvCache {
    /// From keys and values `[m, D]` (heads in contiguous column blocks).
    pub fn new(k: &Matrix, v: &Matrix, n_heads: usize) -> Result<Self> {
        let mut c = Self::default();
        c.fill(k, v, n_heads)?;
        Ok(c)
    }

    /// Refills from keys and values `[m, D]`, reusing the buffers.
    pub fn fill(&mut self, k: &Matrix, v: &Matrix, n_heads: usize) -> Result<()> {
        let (m, dm) = (k.rows(), k.cols());
        if n_heads == 0 || dm % n_heads != 0 || v.shape() != k.shape() || m == 0 {
            return Err(Error::Shape {
                op: "KvCache".into(),
                expected: format!("k, v [m ≥ 1, D] with D divisible by n_heads = {n_heads}"),
                got: format!("k {:?}, v {:?}", k.shape(), v.shape()),
            });
        }
        let d = dm / n_heads;
        if self.kt.shape() != [dm, m] {
            self.kt.reset_zeros(dm, m);
            self.vh.reset_zeros(n_heads * m, d);
        }
        for j in 0..m {
            let kr = k.row(j);
            for (c, &x) in kr.iter().enumerate() {
                self.kt.data_mut()[c * m + j] = x;
            }
            let vr = v.row(j);
            for h in 0..n_heads {
                self.vh
                    .row_mut(h * m + j)
                    .copy_from_slice(&vr[h * d..(h + 1) * d]);
            }
        }
        self.n_heads = n_heads;
        self.len = m;
        Ok(())
    }

    /// Context tokens m.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when empty (never, once built).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Width D.
    pub fn width(&self) -> usize {
        self.kt.rows()
    }

    /// Key `j`, all heads `[D]` (gathered; for tests).
    pub fn key(&self, j: usize) -> Vec<f32> {
        (0..self.kt.rows()).map(|c| self.kt.at(c, j)).collect()
    }

    /// Value `j`, all heads `[D]` (gathered; for tests).
    pub fn value(&self, j: usize) -> Vec<f32> {
        (0..self.n_heads)
            .flat_map(|h| self.vh.row(h * self.len + j).to_vec())
            .collect()
    }
}

/// `softmax(q_h k_hᵀ / √d) v_h` per head, written into `out` (no output projection).
///
/// # Shapes: q [n, D], kv of m tokens, width D → out [n, D]
pub fn attend_into(
    q: &Matrix,
    kv: &KvCache,
    out: &mut Matrix,
    scratch: &mut AttnScratch,
) -> Result<()> {
    let (n, dm, m, nh) = (q.rows(), q.cols(), kv.len, kv.n_heads);
    if nh == 0 || m == 0 || kv.width() != dm {
        return Err(Error::Shape {
            op: "attention".into(),
            expected: format!("q [n, {}] against {m} cached keys", kv.width()),
            got: format!("q {:?}", q.shape()),
        });
    }
    let d = dm / nh;
    let scale = 1.0 / (d as f32).sqrt();
    if out.shape() != [n, dm] {
        out.reset_zeros(n, dm);
    }
    if scratch.scores.shape() != [n, m] {
        scratch.scores.reset_zeros(n, m);
    }
    for h in 0..nh {
        let c = h * d;
        gemm(
            scratch.scores.as_mut(),
            Accum::Replace,
            q.cols_view(c, d),
            kv.kt.as_ref().subrows(c, d),
            scale,
        );
        for i in 0..n {
            softmax_row(scratch.scores.row_mut(i));
        }
        gemm(
            out.as_mut().subcols_mut(c, d),
            Accum::Replace,
            scratch.scores.as_ref(),
            kv.vh.as_ref().subrows(h * m, m),
            1.0,
        );
    }
    Ok(())
}

/// Reusable buffers of [`Attention`]'s forwards.
#[derive(Debug, Clone, Default)]
pub struct AttentionScratch {
    q: Matrix,
    k: Matrix,
    v: Matrix,
    att: Matrix,
    own: KvCache,
    attn: AttnScratch,
    /// One sequence's rows of a batch (queries, keys, values, attention output).
    seq_q: Matrix,
    seq_k: Matrix,
    seq_v: Matrix,
    seq_att: Matrix,
}

/// Copies rows `start..start + n` of `src` into `dst` (reshaped to `[n, cols]`).
pub fn rows_into(src: &Matrix, start: usize, n: usize, dst: &mut Matrix) {
    let d = src.cols();
    if dst.shape() != [n, d] {
        dst.reset_zeros(n, d);
    }
    dst.data_mut()
        .copy_from_slice(&src.data()[start * d..(start + n) * d]);
}

/// Writes `src [n, cols]` over rows `start..start + n` of `dst` (same width).
pub fn rows_from(dst: &mut Matrix, start: usize, src: &Matrix) {
    let d = src.cols();
    dst.data_mut()[start * d..(start + src.rows()) * d].copy_from_slice(src.data());
}

/// The rows per sequence of a batch of `b` sequences stacked in `x` (all of one length).
fn rows_per_sequence(x: &Matrix, b: usize) -> Result<usize> {
    if b == 0 || !x.rows().is_multiple_of(b) {
        return Err(Error::Shape {
            op: "batched attention".into(),
            expected: format!("rows a multiple of the {b} sequences"),
            got: format!("x {:?}", x.shape()),
        });
    }
    Ok(x.rows() / b)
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
        if n_heads == 0 || !dm.is_multiple_of(n_heads) {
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
    /// # Shapes: ctx [m, D_kv] → m keys and values of width D
    pub fn kv(&self, ctx: &Matrix) -> Result<KvCache> {
        let mut cache = KvCache::default();
        self.kv_into(ctx, &mut cache, &mut AttentionScratch::default())?;
        Ok(cache)
    }

    /// [`Attention::kv`] into `cache`, reusing its buffers and `s`'s.
    pub fn kv_into(
        &self,
        ctx: &Matrix,
        cache: &mut KvCache,
        s: &mut AttentionScratch,
    ) -> Result<()> {
        self.k_proj.forward_into(ctx, &mut s.k)?;
        self.v_proj.forward_into(ctx, &mut s.v)?;
        cache.fill(&s.k, &s.v, self.n_heads)
    }

    /// Attention of `x`'s queries to cached keys/values.
    ///
    /// # Shapes: x [n, D], kv [m, D] → [n, D]
    pub fn forward_cross(&self, x: &Matrix, kv: &KvCache) -> Result<Matrix> {
        let mut out = Matrix::default();
        self.forward_cross_into(x, kv, &mut out, &mut AttentionScratch::default())?;
        Ok(out)
    }

    /// [`Attention::forward_cross`] into `out`, reusing `s`.
    pub fn forward_cross_into(
        &self,
        x: &Matrix,
        kv: &KvCache,
        out: &mut Matrix,
        s: &mut AttentionScratch,
    ) -> Result<()> {
        self.q_proj.forward_into(x, &mut s.q)?;
        attend_into(&s.q, kv, &mut s.att, &mut s.attn)?;
        self.o_proj.forward_into(&s.att, out)
    }

    /// Self-attention over all tokens of `x` (no mask).
    ///
    /// # Shapes: x [n, D] → [n, D]
    pub fn forward_self(&self, x: &Matrix) -> Result<Matrix> {
        let mut out = Matrix::default();
        self.forward_self_into(x, &mut out, &mut AttentionScratch::default())?;
        Ok(out)
    }

    /// [`Attention::forward_self`] into `out`, reusing `s`.
    pub fn forward_self_into(
        &self,
        x: &Matrix,
        out: &mut Matrix,
        s: &mut AttentionScratch,
    ) -> Result<()> {
        self.k_proj.forward_into(x, &mut s.k)?;
        self.v_proj.forward_into(x, &mut s.v)?;
        let mut own = std::mem::take(&mut s.own);
        own.fill(&s.k, &s.v, self.n_heads)?;
        let r = self.forward_cross_into(x, &own, out, s);
        s.own = own;
        r
    }

    /// [`Attention::forward_cross_into`] over `b` independent sequences stacked in `x` (n
    /// rows each), sequence `i` attending to `kv(i)`. The projections run once over
    /// every row (each weight read once for the batch); the attention runs per sequence.
    /// Each row's result is the single-sequence one (the products are row-independent).
    ///
    /// # Shapes: x [B·n, D], kv(i) of m_i keys → [B·n, D]
    pub fn forward_cross_batch_into<'k>(
        &self,
        x: &Matrix,
        b: usize,
        kv: impl Fn(usize) -> &'k KvCache,
        out: &mut Matrix,
        s: &mut AttentionScratch,
    ) -> Result<()> {
        let n = rows_per_sequence(x, b)?;
        self.q_proj.forward_into(x, &mut s.q)?;
        prepare_att(s, b * n);
        for i in 0..b {
            attend_sequence(s, i, n, kv(i))?;
        }
        self.o_proj.forward_into(&s.att, out)
    }

    /// [`Attention::forward_self_into`] over `b` independent sequences stacked in `x`
    /// (n rows each): each attends to its own rows only.
    ///
    /// # Shapes: x [B·n, D] → [B·n, D]
    pub fn forward_self_batch_into(
        &self,
        x: &Matrix,
        b: usize,
        out: &mut Matrix,
        s: &mut AttentionScratch,
    ) -> Result<()> {
        let n = rows_per_sequence(x, b)?;
        self.k_proj.forward_into(x, &mut s.k)?;
        self.v_proj.forward_into(x, &mut s.v)?;
        self.q_proj.forward_into(x, &mut s.q)?;
        prepare_att(s, b * n);
        let mut own = std::mem::take(&mut s.own);
        let mut r = Ok(());
        for i in 0..b {
            rows_into(&s.k, i * n, n, &mut s.seq_k);
            rows_into(&s.v, i * n, n, &mut s.seq_v);
            r = own
                .fill(&s.seq_k, &s.seq_v, self.n_heads)
                .and_then(|()| attend_sequence(s, i, n, &own));
            if r.is_err() {
                break;
            }
        }
        s.own = own;
        r?;
        self.o_proj.forward_into(&s.att, out)
    }
}

/// Shapes `s.att` for `rows` rows of `s.q`'s width.
fn prepare_att(s: &mut AttentionScratch, rows: usize) {
    let d = s.q.cols();
    if s.att.shape() != [rows, d] {
        s.att.reset_zeros(rows, d);
    }
}

/// Rows `i·n..(i+1)·n` of `s.att` = the attention of the same rows of `s.q` to `kv`.
fn attend_sequence(s: &mut AttentionScratch, i: usize, n: usize, kv: &KvCache) -> Result<()> {
    rows_into(&s.q, i * n, n, &mut s.seq_q);
    attend_into(&s.seq_q, kv, &mut s.seq_att, &mut s.attn)?;
    rows_from(&mut s.att, i * n, &s.seq_att);
    Ok(())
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
        let gather = |f: &dyn Fn(usize) -> Vec<f32>| {
            Matrix::from_vec(5, dm, (0..5).flat_map(f).collect()).unwrap()
        };
        let (k, v) = (gather(&|j| kv.key(j)), gather(&|j| kv.value(j)));
        assert_eq!(k, att.k_proj.forward(&ctx).unwrap());
        assert_eq!(v, att.v_proj.forward(&ctx).unwrap());
        let want = att.o_proj.forward(&naive(&q, &k, &v, nh)).unwrap();
        assert!(got.max_abs_diff(&want).unwrap() < 1e-5);
        assert!(att.forward_self(&x).is_err()); // x has width 8, k/v expect 6
        assert!(att.forward_cross(&Matrix::zeros(2, 5), &kv).is_err());
    }

    #[test]
    fn attend_matches_naive_and_checks_widths() {
        let (dm, nh) = (6, 3);
        let q = Matrix::from_fn(2, dm, |i, j| ((i + j) as f32 * 0.3).sin());
        let k = Matrix::from_fn(5, dm, |i, j| ((i * 2 + j) as f32 * 0.7).cos());
        let v = Matrix::from_fn(5, dm, |i, j| (i as f32) - (j as f32) * 0.2);
        let mut out = Matrix::default();
        let mut sc = AttnScratch::default();
        let kv = KvCache::new(&k, &v, nh).unwrap();
        attend_into(&q, &kv, &mut out, &mut sc).unwrap();
        assert!(out.max_abs_diff(&naive(&q, &k, &v, nh)).unwrap() < 1e-5);
        assert!(attend_into(&Matrix::zeros(2, 4), &kv, &mut out, &mut sc).is_err());
        assert!(KvCache::new(&Matrix::zeros(0, dm), &Matrix::zeros(0, dm), nh).is_err());
        assert!(KvCache::new(&k, &v, 4).is_err());
    }
}
