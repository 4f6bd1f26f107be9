//! Dense f64 linear algebra on row-major matrices, through faer.
//!
//! Strategies need little of it (FlexLoRA's SVD, FLoRA's stacked products, the convex oracle's
//! solves), always in f64 whatever the parameters' dtype.

use crate::FedError;

/// A dense row-major f64 matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct Mat {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// `rows * cols` elements, row-major.
    pub data: Vec<f64>,
}

impl Mat {
    /// A zero matrix.
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self { rows, cols, data: vec![0.0; rows * cols] }
    }

    /// The identity.
    pub fn eye(n: usize) -> Self {
        let mut m = Self::zeros(n, n);
        for i in 0..n {
            m.data[i * n + i] = 1.0;
        }
        m
    }

    /// Wraps row-major data; the length must be `rows * cols`.
    pub fn from_vec(rows: usize, cols: usize, data: Vec<f64>) -> Result<Self, FedError> {
        if data.len() != rows * cols {
            return Err(FedError::Linalg(format!(
                "{} elements for a {rows}x{cols} matrix",
                data.len()
            )));
        }
        Ok(Self { rows, cols, data })
    }

    /// Element (i, j).
    pub fn at(&self, i: usize, j: usize) -> f64 {
        self.data[i * self.cols + j]
    }

    /// Sets element (i, j).
    pub fn set(&mut self, i: usize, j: usize, v: f64) {
        self.data[i * self.cols + j] = v;
    }

    fn to_faer(&self) -> faer::Mat<f64> {
        faer::Mat::from_fn(self.rows, self.cols, |i, j| self.at(i, j))
    }

    fn from_faer(m: faer::MatRef<'_, f64>) -> Self {
        let mut out = Self::zeros(m.nrows(), m.ncols());
        for i in 0..m.nrows() {
            for j in 0..m.ncols() {
                out.data[i * m.ncols() + j] = m[(i, j)];
            }
        }
        out
    }

    /// `self · other`.
    pub fn matmul(&self, other: &Self) -> Result<Self, FedError> {
        if self.cols != other.rows {
            return Err(FedError::Linalg(format!(
                "cannot multiply {}x{} by {}x{}",
                self.rows, self.cols, other.rows, other.cols
            )));
        }
        let p = self.to_faer() * other.to_faer();
        Ok(Self::from_faer(p.as_ref()))
    }

    /// `self · v`.
    pub fn matvec(&self, v: &[f64]) -> Vec<f64> {
        (0..self.rows)
            .map(|i| {
                self.data[i * self.cols..(i + 1) * self.cols]
                    .iter()
                    .zip(v)
                    .map(|(a, b)| a * b)
                    .sum()
            })
            .collect()
    }

    /// `self + s·other`.
    pub fn add_scaled(&self, s: f64, other: &Self) -> Self {
        let data = self.data.iter().zip(&other.data).map(|(a, b)| a + s * b).collect();
        Self { rows: self.rows, cols: self.cols, data }
    }

    /// Transpose.
    pub fn t(&self) -> Self {
        let mut out = Self::zeros(self.cols, self.rows);
        for i in 0..self.rows {
            for j in 0..self.cols {
                out.data[j * self.rows + i] = self.at(i, j);
            }
        }
        out
    }

    /// Solves `self · x = b` (LU with partial pivoting); `self` must be square and invertible.
    pub fn solve(&self, b: &[f64]) -> Result<Vec<f64>, FedError> {
        use faer::linalg::solvers::Solve;
        if self.rows != self.cols || b.len() != self.rows {
            return Err(FedError::Linalg(format!(
                "cannot solve a {}x{} system with a right-hand side of {}",
                self.rows,
                self.cols,
                b.len()
            )));
        }
        let lu = self.to_faer().partial_piv_lu();
        let mut rhs = faer::Mat::from_fn(b.len(), 1, |i, _| b[i]);
        lu.solve_in_place(rhs.as_mut());
        let x: Vec<f64> = (0..b.len()).map(|i| rhs[(i, 0)]).collect();
        if x.iter().any(|v| !v.is_finite()) {
            return Err(FedError::Linalg("singular system".into()));
        }
        Ok(x)
    }

    /// Solves `self · X = B` column by column.
    pub fn solve_mat(&self, b: &Self) -> Result<Self, FedError> {
        let mut out = Self::zeros(b.rows, b.cols);
        for j in 0..b.cols {
            let col: Vec<f64> = (0..b.rows).map(|i| b.at(i, j)).collect();
            for (i, v) in self.solve(&col)?.into_iter().enumerate() {
                out.set(i, j, v);
            }
        }
        Ok(out)
    }

    /// `self^k` by repeated squaring.
    pub fn pow(&self, mut k: u32) -> Result<Self, FedError> {
        let mut base = self.clone();
        let mut acc = Self::eye(self.rows);
        while k > 0 {
            if k & 1 == 1 {
                acc = acc.matmul(&base)?;
            }
            base = base.matmul(&base)?;
            k >>= 1;
        }
        Ok(acc)
    }

    /// Frobenius norm.
    pub fn frobenius(&self) -> f64 {
        self.data.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    /// Thin SVD: `self = U · diag(s) · Vᵀ`, singular values non-increasing.
    pub fn svd(&self) -> Result<Svd, FedError> {
        let svd = self.to_faer().thin_svd().map_err(|e| FedError::Linalg(format!("SVD: {e:?}")))?;
        let s = svd.S().column_vector();
        Ok(Svd {
            u: Self::from_faer(svd.U()),
            s: (0..s.nrows()).map(|i| s[i]).collect(),
            v: Self::from_faer(svd.V()),
        })
    }
}

/// A thin singular value decomposition.
#[derive(Debug, Clone)]
pub struct Svd {
    /// Left singular vectors, rows x k.
    pub u: Mat,
    /// Singular values, non-increasing, k of them.
    pub s: Vec<f64>,
    /// Right singular vectors, cols x k.
    pub v: Mat,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solve_svd_pow_agree_with_hand_results() {
        let a = Mat::from_vec(2, 2, vec![4.0, 1.0, 2.0, 3.0]).unwrap();
        let x = a.solve(&[1.0, 2.0]).unwrap();
        assert!((x[0] - 0.1).abs() < 1e-14 && (x[1] - 0.6).abs() < 1e-14, "{x:?}");
        let sq = a.pow(2).unwrap();
        assert_eq!(sq, a.matmul(&a).unwrap());
        let svd = a.svd().unwrap();
        let mut back = Mat::zeros(2, 2);
        for i in 0..2 {
            for j in 0..2 {
                back.set(i, j, (0..2).map(|k| svd.u.at(i, k) * svd.s[k] * svd.v.at(j, k)).sum());
            }
        }
        assert!(back.add_scaled(-1.0, &a).frobenius() < 1e-12);
        assert!(svd.s[0] >= svd.s[1]);
        assert!(Mat::zeros(2, 2).solve(&[1.0, 1.0]).is_err());
        assert!(Mat::from_vec(2, 2, vec![1.0]).is_err());
    }
}
