//! `Linear`: PyTorch `nn.Linear`, `y = x Wᵀ + b` with `W` given `[out, in]` (its state_dict
//! layout) and kept as `Wᵀ [in, out]` packed in column panels once at load
//! ([`crate::kernels::PackedMatrix`]): no packing per call, no strided weight reads.

use crate::error::{Error, Result};
use crate::kernels::PackedMatrix;
use crate::tensor::Matrix;
use crate::weights::Weights;

/// An affine map with a PyTorch-layout weight `[out, in]` and an optional bias `[out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    name: String,
    /// `Wᵀ [in, out]`, packed.
    weight_t: PackedMatrix,
    bias: Option<Vec<f32>>,
}

impl Linear {
    /// From a weight `[out, in]` and an optional bias `[out]`; `name` is used in errors.
    pub fn new(name: impl Into<String>, weight: Matrix, bias: Option<Vec<f32>>) -> Result<Self> {
        let name = name.into();
        if let Some(b) = &bias
            && b.len() != weight.rows()
        {
            return Err(Error::shape(
                format!("Linear({name}).bias"),
                format!("[{}]", weight.rows()),
                &[b.len()],
            ));
        }
        Ok(Self {
            name,
            weight_t: PackedMatrix::pack(weight.cols(), weight.rows(), weight.transpose().data()),
            bias,
        })
    }

    /// Loads `{prefix}.weight` `[out_dim, in_dim]` and, if `bias`, `{prefix}.bias` `[out_dim]`.
    pub fn load(w: &Weights, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        let weight = w.matrix("weight", out_dim, in_dim);
        let bias = bias.then(|| w.vector("bias", out_dim));
        Self::new(w.prefix(), weight, bias)
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.weight_t.rows()
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.weight_t.cols()
    }

    /// The transposed weight `Wᵀ [in, out]`, packed.
    pub fn weight_t(&self) -> &PackedMatrix {
        &self.weight_t
    }

    /// The bias `[out]`, if any.
    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref()
    }

    /// `y = x Wᵀ + b`.
    ///
    /// # Shapes: x [n, in] → [n, out]
    pub fn forward(&self, x: &Matrix) -> Result<Matrix> {
        let mut out = Matrix::zeros(x.rows(), self.out_dim());
        self.forward_into(x, &mut out)?;
        Ok(out)
    }

    /// `out = x Wᵀ + b`, reusing `out`'s allocation (it is reshaped to `[n, out]`).
    ///
    /// # Shapes: x [n, in], out any → [n, out]
    pub fn forward_into(&self, x: &Matrix, out: &mut Matrix) -> Result<()> {
        if x.cols() != self.in_dim() {
            return Err(Error::shape(
                format!("Linear({}) input", self.name),
                format!("[n, {}]", self.in_dim()),
                &x.shape(),
            ));
        }
        if out.shape() != [x.rows(), self.out_dim()] {
            out.reset_zeros(x.rows(), self.out_dim());
        }
        self.weight_t
            .matmul_into(out.as_mut(), x.as_ref(), 1.0, false);
        if let Some(b) = &self.bias {
            for i in 0..x.rows() {
                for (o, bj) in out.row_mut(i).iter_mut().zip(b) {
                    *o += bj;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::MapSource;

    #[test]
    fn matches_pytorch_convention() {
        // W [out=2, in=3]
        let w = Matrix::from_vec(2, 3, vec![1.0, 0.0, -1.0, 2.0, 1.0, 0.5]).unwrap();
        let lin = Linear::new("t", w, Some(vec![0.5, -1.0])).unwrap();
        let x = Matrix::from_vec(1, 3, vec![1.0, 2.0, 3.0]).unwrap();
        let y = lin.forward(&x).unwrap();
        assert_eq!(y.data(), &[1.0 - 3.0 + 0.5, 2.0 + 2.0 + 1.5 - 1.0]);
    }

    #[test]
    fn bad_shapes_are_errors_naming_the_layer() {
        let mut m = MapSource::new();
        m.insert("blk.q_proj.weight", &[4, 3], vec![0.1; 12])
            .unwrap();
        let w = Weights::new(m);
        let lin = Linear::load(&w.pp("blk.q_proj"), 3, 4, false).unwrap();
        w.finish().unwrap();
        let err = lin.forward(&Matrix::zeros(2, 5)).unwrap_err();
        assert!(err.to_string().contains("blk.q_proj"), "{err}");
        assert!(Linear::new("b", Matrix::zeros(2, 2), Some(vec![0.0; 3])).is_err());
    }
}
