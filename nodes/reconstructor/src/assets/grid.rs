//! A dense 2-D raster over an xy box (row-major, `NaN` = empty) and the separable
//! filters the crown splitter needs. Everything is serial and index-ordered: a raster is
//! one cluster's footprint, small enough that threads would not pay.

/// A raster of `nx × ny` cells of side `cell_m` whose cell (0, 0) starts at `origin`.
#[derive(Debug, Clone)]
pub(crate) struct Raster {
    pub origin: [f64; 2],
    pub cell_m: f64,
    pub nx: usize,
    pub ny: usize,
    pub v: Vec<f64>,
}

impl Raster {
    /// An empty raster covering `[lo, hi]` plus `margin` cells on each side.
    pub fn covering(lo: [f64; 2], hi: [f64; 2], cell_m: f64, margin: usize) -> Self {
        let m = margin as f64 * cell_m;
        let origin = [lo[0] - m, lo[1] - m];
        let nx = ((hi[0] - origin[0] + m) / cell_m).floor() as usize + 1;
        let ny = ((hi[1] - origin[1] + m) / cell_m).floor() as usize + 1;
        Self { origin, cell_m, nx, ny, v: vec![f64::NAN; nx * ny] }
    }

    /// Cell index of `p` (clamped into the raster).
    pub fn index(&self, p: [f64; 3]) -> usize {
        let i = (((p[0] - self.origin[0]) / self.cell_m).floor().max(0.0) as usize).min(self.nx - 1);
        let j = (((p[1] - self.origin[1]) / self.cell_m).floor().max(0.0) as usize).min(self.ny - 1);
        j * self.nx + i
    }

    /// Cell centre of index `c`.
    pub fn center(&self, c: usize) -> [f64; 2] {
        let (i, j) = (c % self.nx, c / self.nx);
        [self.origin[0] + (i as f64 + 0.5) * self.cell_m, self.origin[1] + (j as f64 + 0.5) * self.cell_m]
    }

    fn with(&self, v: Vec<f64>) -> Self {
        Self { v, ..self.clone() }
    }

    /// Maximum over the `(2r+1)²` square around each cell, ignoring empty cells (a cell
    /// stays empty when its whole window is).
    pub fn max_filter(&self, r: usize) -> Self {
        let pass = |src: &[f64], along_x: bool| {
            let mut out = vec![f64::NAN; src.len()];
            for j in 0..self.ny {
                for i in 0..self.nx {
                    let (c, n) = if along_x { (i, self.nx) } else { (j, self.ny) };
                    let mut m = f64::NAN;
                    for k in c.saturating_sub(r)..=(c + r).min(n - 1) {
                        let idx = if along_x { j * self.nx + k } else { k * self.nx + i };
                        let x = src[idx];
                        if !x.is_nan() && (m.is_nan() || x > m) {
                            m = x;
                        }
                    }
                    out[j * self.nx + i] = m;
                }
            }
            out
        };
        let a = pass(&self.v, true);
        self.with(pass(&a, false))
    }

    /// Mean over the `(2r+1)²` square of the non-empty cells, for non-empty cells only
    /// (empty cells stay empty: the footprint does not grow).
    pub fn mean_filter(&self, r: usize) -> Self {
        let pass = |src: &[(f64, f64)], along_x: bool| {
            let mut out = vec![(0.0, 0.0); src.len()];
            for j in 0..self.ny {
                for i in 0..self.nx {
                    let (c, n) = if along_x { (i, self.nx) } else { (j, self.ny) };
                    let mut acc = (0.0, 0.0);
                    for k in c.saturating_sub(r)..=(c + r).min(n - 1) {
                        let idx = if along_x { j * self.nx + k } else { k * self.nx + i };
                        acc.0 += src[idx].0;
                        acc.1 += src[idx].1;
                    }
                    out[j * self.nx + i] = acc;
                }
            }
            out
        };
        let sums: Vec<(f64, f64)> = self.v.iter().map(|&x| if x.is_nan() { (0.0, 0.0) } else { (x, 1.0) }).collect();
        let s = pass(&pass(&sums, true), false);
        self.with(self.v.iter().zip(s).map(|(&x, (sum, n))| if x.is_nan() { f64::NAN } else { sum / n }).collect())
    }

    /// The 4-neighbours of cell `c`.
    pub fn neighbours(&self, c: usize) -> impl Iterator<Item = usize> + '_ {
        let (i, j) = (c % self.nx, c / self.nx);
        let l = (i > 0).then(|| c - 1);
        let r = (i + 1 < self.nx).then(|| c + 1);
        let d = (j > 0).then(|| c - self.nx);
        let u = (j + 1 < self.ny).then(|| c + self.nx);
        [l, r, d, u].into_iter().flatten()
    }
}
