//! The pose grid over a voxel grid: the (x, y) voxel columns a sweep places skeletons over.

use crate::core::formats::grid::Grid;

/// (ix, iy) of the voxel columns poses stand on: every `stride`-th column whose centre lies
/// inside the room's recorded extent ([`crate::core::formats::grid::GridMeta::extent`]; every column for a grid
/// without one).
///
/// # Errors
/// When the grid's metadata holds a malformed extent.
pub fn pose_cells(grid: &Grid, stride: u32) -> Result<Vec<(u32, u32)>, String> {
    let v = grid.meta.voxel_size_m;
    let o = grid.meta.origin_m;
    let (lo, hi) = match grid.meta.extent()? {
        Some(e) => (e.extent_min_m, e.extent_max_m),
        None => ([f64::MIN; 3], [f64::MAX; 3]),
    };
    let mut out = Vec::new();
    let s = stride.max(1) as usize;
    for ix in (0..grid.meta.dims[0]).step_by(s) {
        let x = o[0] + (ix as f64 + 0.5) * v;
        if x < lo[0] || x > hi[0] {
            continue;
        }
        for iy in (0..grid.meta.dims[1]).step_by(s) {
            let y = o[1] + (iy as f64 + 0.5) * v;
            if y >= lo[1] && y <= hi[1] {
                out.push((ix as u32, iy as u32));
            }
        }
    }
    Ok(out)
}
