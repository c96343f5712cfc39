//! Road surface: voxel downsampling, then screened Poisson reconstruction on a height
//! field, trimmed to the road footprint, then a crack-free quadtree simplification.
//!
//! # Why a height field
//! A road surface is the graph of a function `z = H(x, y)`: the indicator function of
//! Kazhdan's screened Poisson reconstruction has its level set there, and its gradient
//! field is the normal field. Restricted to graphs, the screened Poisson energy becomes a
//! 2-D problem on a regular grid of heights `H_ij` (cell side `h`):
//!
//! ```text
//! E(H) = Σ_edges (H_b − H_a − h·g_ab)²  +  α' Σ_points (B_H(p) − z_p)²
//! ```
//!
//! - the **gradient term** asks the surface's slope along each grid edge to match the
//!   slope `g = (−n_x/n_z, −n_y/n_z)` of the point normals (the Poisson part: `∇H ≈ V`);
//! - the **screening term** asks the bilinear surface `B_H` to pass through the points
//!   (Kazhdan & Hoppe 2013's point constraints), with `α' = α · cells / points` so that
//!   the point weight `α` means the same at any density.
//!
//! The minimiser solves one sparse symmetric positive-definite system (a 9-point stencil),
//! here by Jacobi-preconditioned conjugate gradients started from the cell means. The
//! "octree depth" of the 3-D method becomes the grid resolution: `depth` d gives cells of
//! `extent / 2^d`; by default the cell equals the voxel size. This is exact for the road
//! (every road point is on the graph), an order of magnitude smaller than a 3-D octree of the
//! same resolution, and trimming is free: only cells that hold points (after closing
//! small holes, e.g. under a parked car) become triangles.
//!
//! # Simplification
//! A road is nearly planar, so the full-resolution grid is far heavier than it needs to be.
//! [`simplify_quadtree`] merges blocks of `2^k` cells whose nodes all lie within a
//! tolerance of the block's bilinear patch (and are all in the footprint); a leaf is
//! triangulated as a fan over every leaf corner on its boundary, so neighbouring leaves of
//! different sizes share edges and the mesh has no cracks.
//!
//! Every sum runs in a fixed order (per-row stencils, fixed-size chunks for dot products), so
//! the surface is the same for any thread count.

use std::time::Instant;

use rayon::prelude::*;
use tjy_cloud::kdtree::Neighbourhood;
use tjy_cloud::normals::{estimate_normals, NormalOptions, Orientation};
use tjy_cloud::{voxel, KdTree};

use crate::error::{ReconError, Result};
use crate::mesh::Mesh;

/// Parameters of [`reconstruct_surface`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SurfaceConfig {
    /// Voxel side for downsampling the input (m); 0 keeps every point.
    pub voxel_m: f64,
    /// Grid depth: cell = largest horizontal extent / 2^depth. `None`: the cell is
    /// `cell_m` when set, else `voxel_m`.
    pub depth: Option<u32>,
    /// Explicit cell side (m), used when `depth` is `None`.
    pub cell_m: Option<f64>,
    /// Screening (point) weight α: how strongly the surface passes through the points
    /// relative to following the normals' slope.
    pub point_weight: f64,
    /// Neighbours for the PCA normals.
    pub normal_neighbours: usize,
    /// Holes up to about twice this many cells across are closed (footprint closing).
    pub close_cells: usize,
    /// Conjugate-gradient limits.
    pub max_iterations: usize,
    pub tolerance: f64,
    /// Simplification tolerance (m, RMS of a merged block's nodes about its plane): 0
    /// keeps the full grid.
    pub simplify_m: f64,
    /// Largest merged block, in cells per side (a power of two).
    pub max_block_cells: usize,
}

impl Default for SurfaceConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.12,
            depth: None,
            cell_m: None,
            point_weight: 4.0,
            normal_neighbours: 16,
            close_cells: 3,
            max_iterations: 3000,
            tolerance: 1e-10,
            simplify_m: 0.0,
            max_block_cells: 64,
        }
    }
}

impl SurfaceConfig {
    /// Checks every parameter, naming the first one out of range.
    pub fn validate(&self) -> Result<()> {
        if !(self.voxel_m.is_finite() && self.voxel_m >= 0.0) {
            return Err(ReconError::param("voxel_m", self.voxel_m, "must be finite and ≥ 0"));
        }
        if let Some(d) = self.depth {
            if !(1..=16).contains(&d) {
                return Err(ReconError::param("depth", d, "must be 1..=16"));
            }
        }
        if let Some(c) = self.cell_m {
            if !(c.is_finite() && c > 0.0) {
                return Err(ReconError::param("cell_m", c, "must be finite and > 0"));
            }
        }
        if self.depth.is_none() && self.cell_m.is_none() && self.voxel_m <= 0.0 {
            return Err(ReconError::param("cell_m", "unset", "set cell_m or depth when voxel_m is 0"));
        }
        if !(self.point_weight.is_finite() && self.point_weight > 0.0) {
            return Err(ReconError::param("point_weight", self.point_weight, "must be finite and > 0"));
        }
        if self.normal_neighbours < 3 {
            return Err(ReconError::param("normal_neighbours", self.normal_neighbours, "must be ≥ 3"));
        }
        if !(self.simplify_m.is_finite() && self.simplify_m >= 0.0) {
            return Err(ReconError::param("simplify_m", self.simplify_m, "must be finite and ≥ 0"));
        }
        if !self.max_block_cells.is_power_of_two() {
            return Err(ReconError::param("max_block_cells", self.max_block_cells, "must be a power of two"));
        }
        Ok(())
    }
}

/// A reconstructed surface and how it was made.
#[derive(Debug, Clone)]
pub struct Surface {
    /// The simplified, trimmed mesh.
    pub mesh: Mesh,
    /// The solved height grid (full resolution).
    pub grid: HeightGrid,
    pub stats: SurfaceStats,
}

/// Figures for the report.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct SurfaceStats {
    pub input_points: usize,
    pub dropped_non_finite: usize,
    pub voxel_points: usize,
    pub cell_m: f64,
    pub nodes: usize,
    pub footprint_cells: usize,
    pub full_triangles: usize,
    pub triangles: usize,
    pub cg_iterations: usize,
    pub cg_relative_residual: f64,
    pub seconds: f64,
}

/// Solved heights on a regular grid; `None` outside the footprint.
#[derive(Debug, Clone)]
pub struct HeightGrid {
    pub origin: [f64; 2],
    pub cell_m: f64,
    /// Nodes per row (x) and rows (y).
    pub nx: usize,
    pub ny: usize,
    /// Row-major node heights (`NaN` where inactive).
    pub z: Vec<f64>,
    /// Row-major footprint cells (`(nx-1) × (ny-1)`).
    pub cells: Vec<bool>,
}

impl HeightGrid {
    /// The surface height at `(x, y)` by bilinear interpolation, `None` outside the
    /// footprint.
    pub fn height(&self, x: f64, y: f64) -> Option<f64> {
        let fx = (x - self.origin[0]) / self.cell_m;
        let fy = (y - self.origin[1]) / self.cell_m;
        if !(fx >= 0.0 && fy >= 0.0) {
            return None;
        }
        let (i, j) = (fx.floor() as usize, fy.floor() as usize);
        if i + 1 >= self.nx || j + 1 >= self.ny || !self.cells[j * (self.nx - 1) + i] {
            return None;
        }
        let (u, v) = (fx - i as f64, fy - j as f64);
        let z = |a: usize, b: usize| self.z[b * self.nx + a];
        Some(
            (1.0 - u) * (1.0 - v) * z(i, j)
                + u * (1.0 - v) * z(i + 1, j)
                + (1.0 - u) * v * z(i, j + 1)
                + u * v * z(i + 1, j + 1),
        )
    }

    /// The full-resolution triangulation of the footprint (two triangles per cell).
    pub fn full_mesh(&self) -> Mesh {
        let mut mesh = Mesh::default();
        let mut id = vec![u32::MAX; self.nx * self.ny];
        let cnx = self.nx - 1;
        for j in 0..self.ny - 1 {
            for i in 0..cnx {
                if !self.cells[j * cnx + i] {
                    continue;
                }
                let mut corner = |a: usize, b: usize, mesh: &mut Mesh| {
                    let k = b * self.nx + a;
                    if id[k] == u32::MAX {
                        id[k] = mesh.push_vertex(self.node_xyz(a, b));
                    }
                    id[k]
                };
                let v00 = corner(i, j, &mut mesh);
                let v10 = corner(i + 1, j, &mut mesh);
                let v11 = corner(i + 1, j + 1, &mut mesh);
                let v01 = corner(i, j + 1, &mut mesh);
                mesh.push_quad(v00, v10, v11, v01);
            }
        }
        mesh
    }

    fn node_xyz(&self, i: usize, j: usize) -> [f64; 3] {
        [self.origin[0] + i as f64 * self.cell_m, self.origin[1] + j as f64 * self.cell_m, self.z[j * self.nx + i]]
    }
}

/// Offsets of the 8 stencil neighbours, in the fixed order every sum uses.
const STENCIL: [(i64, i64); 8] = [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)];

fn stencil_slot(di: i64, dj: i64) -> usize {
    // (di, dj) ∈ {-1,0,1}², not (0,0).
    let k = ((dj + 1) * 3 + (di + 1)) as usize;
    if k > 4 {
        k - 1
    } else {
        k
    }
}

/// Reconstructs the surface through `points` (road surface and marking points).
///
/// # Errors
/// [`ReconError::Param`] for a parameter out of range; [`ReconError::Input`] when fewer
/// than 3 finite points remain or the grid would exceed 100 M nodes.
pub fn reconstruct_surface(points: &[[f64; 3]], cfg: &SurfaceConfig) -> Result<Surface> {
    cfg.validate()?;
    let t0 = Instant::now();
    let finite: Vec<[f64; 3]> = points.iter().copied().filter(|p| p.iter().all(|c| c.is_finite())).collect();
    let mut stats = SurfaceStats {
        input_points: points.len(),
        dropped_non_finite: points.len() - finite.len(),
        ..SurfaceStats::default()
    };
    let pts = if cfg.voxel_m > 0.0 { voxel::voxel_centroids(&finite, cfg.voxel_m)?.points } else { finite };
    stats.voxel_points = pts.len();
    if pts.len() < 3 {
        return Err(ReconError::input("road surface", format!("{} usable points (need at least 3)", pts.len())));
    }
    let (lo, hi) = bounds2(&pts);
    let cell = match (cfg.depth, cfg.cell_m) {
        (Some(d), _) => ((hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-3)) / f64::from(1u32 << d),
        (None, Some(c)) => c,
        (None, None) => cfg.voxel_m,
    };
    stats.cell_m = cell;
    let margin = (cfg.close_cells + 1) as f64 * cell;
    let origin = [((lo[0] - margin) / cell).floor() * cell, ((lo[1] - margin) / cell).floor() * cell];
    let nx = ((hi[0] + margin - origin[0]) / cell).ceil() as usize + 2;
    let ny = ((hi[1] + margin - origin[1]) / cell).ceil() as usize + 2;
    if nx.saturating_mul(ny) > 100_000_000 {
        return Err(ReconError::input(
            "road surface",
            format!("a {nx} x {ny} grid at {cell} m cells is too large; raise voxel_m / cell_m or lower depth"),
        ));
    }
    let cnx = nx - 1;
    let cny = ny - 1;
    let cell_of = |p: &[f64; 3]| -> (usize, usize, f64, f64) {
        let fx = (p[0] - origin[0]) / cell;
        let fy = (p[1] - origin[1]) / cell;
        let (i, j) = (fx.floor() as usize, fy.floor() as usize);
        (i.min(cnx - 1), j.min(cny - 1), fx - i as f64, fy - j as f64)
    };

    // Normals → slopes.
    let tree = KdTree::from_f64(&pts);
    let p32: Vec<[f32; 3]> = tree.points().to_vec();
    let normals = estimate_normals(
        &p32,
        &tree,
        NormalOptions { neighbours: Neighbourhood::Knn(cfg.normal_neighbours), orient: Orientation::PositiveZ },
    )?;

    // Per-cell point sums: count, z, slope.
    let mut count = vec![0u32; cnx * cny];
    let mut zsum = vec![0.0f64; cnx * cny];
    let mut gsum = vec![[0.0f64; 2]; cnx * cny];
    let mut gcount = vec![0u32; cnx * cny];
    for (p, n) in pts.iter().zip(&normals.normals) {
        let (i, j, _, _) = cell_of(p);
        let c = j * cnx + i;
        count[c] += 1;
        zsum[c] += p[2];
        let nz = f64::from(n[2]);
        if nz > 0.7 {
            gsum[c][0] += -f64::from(n[0]) / nz;
            gsum[c][1] += -f64::from(n[1]) / nz;
            gcount[c] += 1;
        }
    }
    let occupied: Vec<bool> = count.iter().map(|&c| c > 0).collect();
    let cells = close_mask(&occupied, cnx, cny, cfg.close_cells);
    stats.footprint_cells = cells.iter().filter(|&&c| c).count();

    // Slopes in every footprint cell: the cell's mean, diffused into empty cells.
    let mut slope: Vec<Option<[f64; 2]>> =
        gsum.iter().zip(&gcount).map(|(g, &n)| (n > 0).then(|| [g[0] / f64::from(n), g[1] / f64::from(n)])).collect();
    diffuse(&mut slope, &cells, cnx, cny);

    // Active nodes.
    let mut node_id = vec![u32::MAX; nx * ny];
    let mut nodes: Vec<(usize, usize)> = Vec::new();
    for j in 0..cny {
        for i in 0..cnx {
            if cells[j * cnx + i] {
                for (a, b) in [(i, j), (i + 1, j), (i, j + 1), (i + 1, j + 1)] {
                    let k = b * nx + a;
                    if node_id[k] == u32::MAX {
                        node_id[k] = 0;
                    }
                }
            }
        }
    }
    for j in 0..ny {
        for i in 0..nx {
            if node_id[j * nx + i] != u32::MAX {
                node_id[j * nx + i] = nodes.len() as u32;
                nodes.push((i, j));
            }
        }
    }
    let n = nodes.len();
    stats.nodes = n;
    let mut diag = vec![1e-12f64; n];
    let mut off = vec![[0.0f64; 8]; n];
    let mut rhs = vec![0.0f64; n];
    let nid = |i: usize, j: usize| node_id[j * nx + i] as usize;

    // Screening term.
    let alpha = cfg.point_weight * stats.footprint_cells as f64 / pts.len() as f64;
    for p in &pts {
        let (i, j, u, v) = cell_of(p);
        let corners = [
            (i, j, (1.0 - u) * (1.0 - v)),
            (i + 1, j, u * (1.0 - v)),
            (i, j + 1, (1.0 - u) * v),
            (i + 1, j + 1, u * v),
        ];
        for &(a, b, wa) in &corners {
            let ia = nid(a, b);
            rhs[ia] += alpha * wa * p[2];
            for &(c, d, wc) in &corners {
                let w = alpha * wa * wc;
                if (a, b) == (c, d) {
                    diag[ia] += w;
                } else {
                    off[ia][stencil_slot(c as i64 - a as i64, d as i64 - b as i64)] += w;
                }
            }
        }
    }
    // Gradient term: every edge of a footprint cell once, its target slope the mean of the
    // footprint cells beside it.
    let mut add_edge = |a: usize, b: usize, axis: usize, target: f64, w: f64| {
        let (ia, ib) = (nid(a % nx, a / nx), nid(b % nx, b / nx));
        diag[ia] += w;
        diag[ib] += w;
        let (di, dj) = if axis == 0 { (1, 0) } else { (0, 1) };
        off[ia][stencil_slot(di, dj)] -= w;
        off[ib][stencil_slot(-di, -dj)] -= w;
        rhs[ia] -= w * target;
        rhs[ib] += w * target;
    };
    for j in 0..ny {
        for i in 0..nx {
            // x edge (i,j)-(i+1,j): cells (i, j-1) and (i, j).
            for axis in 0..2 {
                let (i2, j2) = if axis == 0 { (i + 1, j) } else { (i, j + 1) };
                if i2 >= nx || j2 >= ny {
                    continue;
                }
                let beside: [Option<(usize, usize)>; 2] = if axis == 0 {
                    [j.checked_sub(1).map(|jj| (i, jj)), (j < cny).then_some((i, j))]
                } else {
                    [i.checked_sub(1).map(|ii| (ii, j)), (i < cnx).then_some((i, j))]
                };
                let mut s = 0.0;
                let mut k = 0;
                let mut any_cell = false;
                for (ci, cj) in beside.into_iter().flatten() {
                    if ci < cnx && cj < cny && cells[cj * cnx + ci] {
                        any_cell = true;
                        if let Some(g) = slope[cj * cnx + ci] {
                            s += g[axis];
                            k += 1;
                        }
                    }
                }
                if !any_cell {
                    continue;
                }
                let (target, w) = if k > 0 { (cell * s / k as f64, 1.0) } else { (0.0, 0.05) };
                add_edge(j * nx + i, j2 * nx + i2, axis, target, w);
            }
        }
    }

    // Neighbour indices per node (u32::MAX where absent).
    let nbr: Vec<[u32; 8]> = nodes
        .par_iter()
        .map(|&(i, j)| {
            let mut out = [u32::MAX; 8];
            for (s, &(di, dj)) in STENCIL.iter().enumerate() {
                let (a, b) = (i as i64 + di, j as i64 + dj);
                if a >= 0 && b >= 0 && (a as usize) < nx && (b as usize) < ny {
                    out[s] = node_id[b as usize * nx + a as usize];
                }
            }
            out
        })
        .collect();

    // Start: each node the mean z of the cells around it, else the global mean.
    let zmean = pts.iter().map(|p| p[2]).sum::<f64>() / pts.len() as f64;
    let x0: Vec<f64> = nodes
        .iter()
        .map(|&(i, j)| {
            let (mut s, mut c) = (0.0, 0u32);
            for (a, b) in
                [(i.wrapping_sub(1), j.wrapping_sub(1)), (i, j.wrapping_sub(1)), (i.wrapping_sub(1), j), (i, j)]
            {
                if a < cnx && b < cny {
                    s += zsum[b * cnx + a];
                    c += count[b * cnx + a];
                }
            }
            if c > 0 {
                s / f64::from(c)
            } else {
                zmean
            }
        })
        .collect();
    let system = Stencil { diag, off, nbr };
    let (z, iterations, residual) = conjugate_gradient(&system, &rhs, x0, cfg.max_iterations, cfg.tolerance);
    stats.cg_iterations = iterations;
    stats.cg_relative_residual = residual;

    let mut zgrid = vec![f64::NAN; nx * ny];
    for (k, &(i, j)) in nodes.iter().enumerate() {
        zgrid[j * nx + i] = z[k];
    }
    let grid = HeightGrid { origin, cell_m: cell, nx, ny, z: zgrid, cells };
    stats.full_triangles = 2 * stats.footprint_cells;
    let mesh = if cfg.simplify_m > 0.0 {
        simplify_quadtree(&grid, cfg.simplify_m, cfg.max_block_cells)
    } else {
        grid.full_mesh()
    };
    stats.triangles = mesh.triangles.len();
    stats.seconds = t0.elapsed().as_secs_f64();
    Ok(Surface { mesh, grid, stats })
}

fn bounds2(pts: &[[f64; 3]]) -> ([f64; 2], [f64; 2]) {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for p in pts {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// Morphological closing (dilate then erode by a square of radius `r` cells).
pub(crate) fn close_mask(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    if r == 0 {
        return mask.to_vec();
    }
    let dilated = morph(mask, w, h, r, true);
    morph(&dilated, w, h, r, false)
}

/// Morphological opening (erode then dilate by a square of radius `r` cells): removes
/// everything thinner than `2r + 1` cells.
pub(crate) fn open_mask(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    if r == 0 {
        return mask.to_vec();
    }
    let eroded = morph(mask, w, h, r, false);
    morph(&eroded, w, h, r, true)
}

/// Separable square dilation (`grow`) or erosion; outside the grid counts as empty for
/// dilation and as full for erosion (so closing never eats the border).
fn morph(mask: &[bool], w: usize, h: usize, r: usize, grow: bool) -> Vec<bool> {
    let pass = |src: &[bool], horizontal: bool| -> Vec<bool> {
        let mut out = vec![false; src.len()];
        out.par_chunks_mut(w).enumerate().for_each(|(j, row)| {
            for (i, o) in row.iter_mut().enumerate() {
                let mut acc = !grow;
                for d in -(r as i64)..=(r as i64) {
                    let (a, b) = if horizontal { (i as i64 + d, j as i64) } else { (i as i64, j as i64 + d) };
                    let v = if a < 0 || b < 0 || a as usize >= w || b as usize >= h {
                        !grow
                    } else {
                        src[b as usize * w + a as usize]
                    };
                    if grow {
                        acc |= v;
                    } else {
                        acc &= v;
                    }
                }
                *o = acc;
            }
        });
        out
    };
    let a = pass(mask, true);
    pass(&a, false)
}

/// Fills `None` slopes inside the footprint from their 4-neighbours, pass by pass (in a
/// fixed order), until nothing changes or 64 passes.
fn diffuse(slope: &mut [Option<[f64; 2]>], cells: &[bool], w: usize, h: usize) {
    for _ in 0..64 {
        let prev = slope.to_vec();
        let mut changed = false;
        for j in 0..h {
            for i in 0..w {
                let k = j * w + i;
                if !cells[k] || prev[k].is_some() {
                    continue;
                }
                let mut s = [0.0; 2];
                let mut c = 0;
                for (a, b) in [(i.wrapping_sub(1), j), (i + 1, j), (i, j.wrapping_sub(1)), (i, j + 1)] {
                    if a < w && b < h {
                        if let Some(g) = prev[b * w + a] {
                            s[0] += g[0];
                            s[1] += g[1];
                            c += 1;
                        }
                    }
                }
                if c > 0 {
                    slope[k] = Some([s[0] / c as f64, s[1] / c as f64]);
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
}

/// The system matrix as a 9-point stencil per active node.
struct Stencil {
    diag: Vec<f64>,
    off: Vec<[f64; 8]>,
    nbr: Vec<[u32; 8]>,
}

impl Stencil {
    fn apply(&self, x: &[f64], out: &mut [f64]) {
        out.par_iter_mut().enumerate().for_each(|(k, o)| {
            let mut s = self.diag[k] * x[k];
            for t in 0..8 {
                let j = self.nbr[k][t];
                if j != u32::MAX {
                    s += self.off[k][t] * x[j as usize];
                }
            }
            *o = s;
        });
    }
}

/// A dot product summed in fixed 4096-element chunks, then in order: the same bits for
/// any thread count.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let parts: Vec<f64> =
        a.par_chunks(4096).zip(b.par_chunks(4096)).map(|(x, y)| x.iter().zip(y).map(|(p, q)| p * q).sum()).collect();
    parts.iter().sum()
}

/// Jacobi-preconditioned conjugate gradients; returns the solution, iterations used and
/// the final relative residual `|r| / |b|`.
fn conjugate_gradient(a: &Stencil, b: &[f64], mut x: Vec<f64>, max_iter: usize, tol: f64) -> (Vec<f64>, usize, f64) {
    let n = b.len();
    let inv: Vec<f64> = a.diag.iter().map(|d| 1.0 / d).collect();
    let mut ax = vec![0.0; n];
    a.apply(&x, &mut ax);
    let mut r: Vec<f64> = b.iter().zip(&ax).map(|(b, ax)| b - ax).collect();
    let bnorm = dot(b, b).sqrt().max(1e-300);
    let mut zv: Vec<f64> = r.iter().zip(&inv).map(|(r, i)| r * i).collect();
    let mut p = zv.clone();
    let mut rz = dot(&r, &zv);
    let mut ap = vec![0.0; n];
    let mut it = 0;
    let mut rel = dot(&r, &r).sqrt() / bnorm;
    while it < max_iter && rel > tol {
        a.apply(&p, &mut ap);
        let pap = dot(&p, &ap);
        if pap <= 0.0 {
            break;
        }
        let step = rz / pap;
        x.par_iter_mut().zip(&p).for_each(|(x, p)| *x += step * p);
        r.par_iter_mut().zip(&ap).for_each(|(r, ap)| *r -= step * ap);
        zv.par_iter_mut().zip(&r).zip(&inv).for_each(|((z, r), i)| *z = r * i);
        let rz_new = dot(&r, &zv);
        let beta = rz_new / rz;
        rz = rz_new;
        p.par_iter_mut().zip(&zv).for_each(|(p, z)| *p = z + beta * *p);
        it += 1;
        rel = dot(&r, &r).sqrt() / bnorm;
    }
    (x, it, rel)
}

/// A leaf of the simplification quadtree: block `(i, j)` of `s` cells a side and its
/// least-squares plane `z = a + b·u + c·v` (`u, v` in cells from the block centre).
#[derive(Debug, Clone, Copy)]
struct Leaf {
    i: usize,
    j: usize,
    s: usize,
    plane: [f64; 3],
}

impl Leaf {
    fn at(&self, a: usize, b: usize) -> f64 {
        let half = self.s as f64 / 2.0;
        self.plane[0]
            + self.plane[1] * (a as f64 - self.i as f64 - half)
            + self.plane[2] * (b as f64 - self.j as f64 - half)
    }
}

/// Merges blocks of cells into single patches where the solved heights are planar to
/// within `tol_m` RMS (and 4·`tol_m` at worst), with every cell of the block in the
/// footprint; blocks are aligned to multiples of their size, up to `max_block` cells a
/// side. Each leaf is triangulated as a fan over every leaf corner on its boundary, so
/// leaves of different sizes share edges (no T-junction cracks). A merged leaf's vertices
/// take the mean of the planes of the leaves that share them rather than the noisy node
/// heights: the simplification also averages the reconstruction noise away.
pub fn simplify_quadtree(grid: &HeightGrid, tol_m: f64, max_block: usize) -> Mesh {
    let cnx = grid.nx - 1;
    let cny = grid.ny - 1;
    let top = max_block.max(1);
    let bj = cny.div_ceil(top);
    let bi = cnx.div_ceil(top);
    let leaves: Vec<Leaf> = (0..bj * bi)
        .into_par_iter()
        .map(|b| {
            let mut out = Vec::new();
            split(grid, (b % bi) * top, (b / bi) * top, top, tol_m, &mut out);
            out
        })
        .collect::<Vec<_>>()
        .concat();
    // Leaf corners.
    let mut corner = vec![false; grid.nx * grid.ny];
    for l in &leaves {
        for (a, b) in [(l.i, l.j), (l.i + l.s, l.j), (l.i, l.j + l.s), (l.i + l.s, l.j + l.s)] {
            corner[b * grid.nx + a] = true;
        }
    }
    // Rings (boundary corners counter-clockwise from the leaf's lower-left corner).
    let rings: Vec<Vec<(usize, usize)>> = leaves
        .par_iter()
        .map(|l| {
            let (i, j, s) = (l.i, l.j, l.s);
            let mut ring = Vec::with_capacity(8);
            for a in i..i + s {
                if corner[j * grid.nx + a] {
                    ring.push((a, j));
                }
            }
            for b in j..j + s {
                if corner[b * grid.nx + i + s] {
                    ring.push((i + s, b));
                }
            }
            for a in (i + 1..=i + s).rev() {
                if corner[(j + s) * grid.nx + a] {
                    ring.push((a, j + s));
                }
            }
            for b in (j + 1..=j + s).rev() {
                if corner[b * grid.nx + i] {
                    ring.push((i, b));
                }
            }
            ring
        })
        .collect();
    // Vertex heights: the node itself where a unit leaf uses it, else the mean of the
    // sharing leaves' planes (in leaf order: deterministic).
    let mut acc = vec![(0.0f64, 0u32, false); grid.nx * grid.ny];
    for (l, ring) in leaves.iter().zip(&rings) {
        for &(a, b) in ring {
            let e = &mut acc[b * grid.nx + a];
            if l.s == 1 {
                e.2 = true;
            } else {
                e.0 += l.at(a, b);
                e.1 += 1;
            }
        }
    }
    let mut mesh = Mesh::default();
    let mut id = vec![u32::MAX; grid.nx * grid.ny];
    let mut vid = |a: usize, b: usize, z: Option<f64>, mesh: &mut Mesh| -> u32 {
        let k = b * grid.nx + a;
        if id[k] == u32::MAX {
            let mut v = grid.node_xyz(a, b);
            if let Some(z) = z {
                v[2] = z;
            } else if !acc[k].2 && acc[k].1 > 0 {
                v[2] = acc[k].0 / f64::from(acc[k].1);
            }
            id[k] = mesh.push_vertex(v);
        }
        id[k]
    };
    for (l, ring) in leaves.iter().zip(&rings) {
        let v: Vec<u32> = ring.iter().map(|&(a, b)| vid(a, b, None, &mut mesh)).collect();
        if v.len() == 4 {
            mesh.push_quad(v[0], v[1], v[2], v[3]);
        } else {
            // A fan from the leaf centre (a grid node: only leaves of s ≥ 2 have more than
            // 4 ring corners), on the leaf's plane.
            let (ci, cj) = (l.i + l.s / 2, l.j + l.s / 2);
            let c = vid(ci, cj, Some(l.at(ci, cj)), &mut mesh);
            for k in 0..v.len() {
                mesh.triangles.push([c, v[k], v[(k + 1) % v.len()]]);
            }
        }
    }
    mesh
}

/// The least-squares plane of block `(i, j, s)`'s nodes when they fit it to `tol` RMS and
/// `4·tol` at worst.
fn block_plane(grid: &HeightGrid, i: usize, j: usize, s: usize, tol: f64) -> Option<[f64; 3]> {
    // Plane z = a + b·u + c·v over the (s+1)² nodes, u, v centred: the normal equations
    // are diagonal on a full square lattice.
    let m = (s + 1) as f64;
    let half = s as f64 / 2.0;
    let (mut sz, mut suz, mut svz, mut suu) = (0.0, 0.0, 0.0, 0.0);
    for b in j..=j + s {
        for a in i..=i + s {
            let (u, v) = ((a - i) as f64 - half, (b - j) as f64 - half);
            let z = grid.z[b * grid.nx + a];
            sz += z;
            suz += u * z;
            svz += v * z;
            suu += u * u;
        }
    }
    let n = m * m;
    let plane = [sz / n, suz / suu, svz / suu];
    let (mut ss, mut worst) = (0.0f64, 0.0f64);
    for b in j..=j + s {
        for a in i..=i + s {
            let (u, v) = ((a - i) as f64 - half, (b - j) as f64 - half);
            let r = grid.z[b * grid.nx + a] - (plane[0] + plane[1] * u + plane[2] * v);
            ss += r * r;
            worst = worst.max(r.abs());
        }
    }
    ((ss / n).sqrt() <= tol && worst <= 4.0 * tol).then_some(plane)
}

/// Recursive split of block `(i, j, s)`: keeps it whole when planar enough and full.
fn split(grid: &HeightGrid, i: usize, j: usize, s: usize, tol: f64, out: &mut Vec<Leaf>) {
    let cnx = grid.nx - 1;
    let cny = grid.ny - 1;
    if i >= cnx || j >= cny {
        return;
    }
    if s == 1 {
        if grid.cells[j * cnx + i] {
            out.push(Leaf { i, j, s: 1, plane: [0.0; 3] });
        }
        return;
    }
    if i + s <= cnx && j + s <= cny && (j..j + s).all(|b| (i..i + s).all(|a| grid.cells[b * cnx + a])) {
        if let Some(plane) = block_plane(grid, i, j, s, tol) {
            out.push(Leaf { i, j, s, plane });
            return;
        }
    }
    let h = s / 2;
    split(grid, i, j, h, tol, out);
    split(grid, i + h, j, h, tol, out);
    split(grid, i, j + h, h, tol, out);
    split(grid, i + h, j + h, h, tol, out);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(n: usize, f: impl Fn(f64, f64) -> f64) -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        for j in 0..n {
            for i in 0..n {
                // A jittered lattice (deterministic).
                let x = i as f64 * 0.05 + 0.013 * ((i * 7 + j * 3) % 5) as f64;
                let y = j as f64 * 0.05 + 0.011 * ((i * 3 + j * 5) % 4) as f64;
                pts.push([x, y, f(x, y)]);
            }
        }
        pts
    }

    #[test]
    fn tilted_plane_is_exact_and_collapses_to_few_triangles() {
        let f = |x: f64, y: f64| 0.01 * x - 0.006 * y + 3.0;
        let pts = plane(200, f);
        let s =
            reconstruct_surface(&pts, &SurfaceConfig { close_cells: 0, simplify_m: 0.001, ..SurfaceConfig::default() })
                .unwrap();
        let mut worst = 0.0f64;
        for v in &s.grid.full_mesh().vertices {
            worst = worst.max((v[2] - f(v[0], v[1])).abs());
        }
        assert!(worst < 1e-6, "worst vertex error {worst}");
        assert!(s.stats.triangles * 5 < s.stats.full_triangles, "{:?}", s.stats);
        // Simplified mesh covers the same area.
        let full = s.grid.full_mesh().area();
        assert!((s.mesh.area() - full).abs() < 1e-6 * full);
    }

    #[test]
    fn same_for_any_thread_count() {
        let pts = plane(120, |x, y| (x * 0.7).sin() * 0.05 + 0.02 * y);
        let cfg = SurfaceConfig::default();
        let a = reconstruct_surface(&pts, &cfg).unwrap();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let b = pool.install(|| reconstruct_surface(&pts, &cfg).unwrap());
        assert_eq!(a.mesh, b.mesh);
    }

    #[test]
    fn bad_input_is_named() {
        let e = reconstruct_surface(&[[f64::NAN; 3]; 10], &SurfaceConfig::default()).unwrap_err();
        assert!(e.to_string().contains("usable points"), "{e}");
        let e =
            reconstruct_surface(&[], &SurfaceConfig { point_weight: -1.0, ..SurfaceConfig::default() }).unwrap_err();
        assert!(e.to_string().contains("point_weight"), "{e}");
    }
}
