//! Binary morphology, connected components, hole filling and the Euclidean distance
//! transform on voxel grids (i fastest, then j, then k).

use rayon::prelude::*;

/// Separable box erosion (`erode = true`) or dilation of a 0/1 mask by `r[a]` voxels
/// along each axis `a` (a `(2r+1)` box; voxels beyond the grid count as unset).
pub fn box_filter(mask: &[u8], dims: [usize; 3], r: [usize; 3], erode: bool) -> Vec<u8> {
    let mut cur = mask.to_vec();
    for axis in 0..3 {
        if r[axis] == 0 || dims[axis] == 1 {
            continue;
        }
        cur = filter_axis(&cur, dims, axis, r[axis], erode);
    }
    cur
}

/// Running-window min/max of one line: `get(t)` reads, `set(t, v)` writes.
fn filter_line(
    n: usize,
    r: usize,
    erode: bool,
    get: impl Fn(usize) -> u8,
    mut set: impl FnMut(usize, u8),
) {
    let mut count = 0usize;
    for t in 0..=r.min(n - 1) {
        count += get(t) as usize;
    }
    for t in 0..n {
        let w = (t + r + 1).min(n) - t.saturating_sub(r);
        let v = if erode {
            count == w && t >= r && t + r < n
        } else {
            count > 0
        };
        set(t, v as u8);
        if t + r + 1 < n {
            count += get(t + r + 1) as usize;
        }
        if t >= r {
            count -= get(t - r) as usize;
        }
    }
}

fn filter_axis(src: &[u8], dims: [usize; 3], axis: usize, r: usize, erode: bool) -> Vec<u8> {
    let (nx, ny, nz) = (dims[0], dims[1], dims[2]);
    let plane = nx * ny;
    let mut out = vec![0u8; src.len()];
    match axis {
        0 => out
            .par_chunks_mut(nx)
            .zip(src.par_chunks(nx))
            .for_each(|(o, s)| {
                filter_line(nx, r, erode, |t| s[t], |t, v| o[t] = v);
            }),
        1 => out
            .par_chunks_mut(plane)
            .zip(src.par_chunks(plane))
            .for_each(|(o, s)| {
                for i in 0..nx {
                    filter_line(ny, r, erode, |t| s[t * nx + i], |t, v| o[t * nx + i] = v);
                }
            }),
        _ => {
            // Columns along k: transposed into contiguous lines and back.
            let mut tmp = vec![0u8; src.len()];
            tmp.par_chunks_mut(nz).enumerate().for_each(|(c, o)| {
                filter_line(nz, r, erode, |t| src[c + t * plane], |t, v| o[t] = v);
            });
            out.par_chunks_mut(plane).enumerate().for_each(|(k, o)| {
                for (c, x) in o.iter_mut().enumerate() {
                    *x = tmp[c * nz + k];
                }
            });
        }
    }
    out
}

/// Calls `f` with the linear index of each 6-neighbour of voxel `v` inside the grid.
#[inline]
pub fn neighbours6(v: usize, dims: [usize; 3], mut f: impl FnMut(usize)) {
    let (nx, ny, nz) = (dims[0], dims[1], dims[2]);
    let plane = nx * ny;
    let (i, j, k) = (v % nx, (v / nx) % ny, v / plane);
    if i > 0 {
        f(v - 1);
    }
    if i + 1 < nx {
        f(v + 1);
    }
    if j > 0 {
        f(v - nx);
    }
    if j + 1 < ny {
        f(v + nx);
    }
    if k > 0 {
        f(v - plane);
    }
    if k + 1 < nz {
        f(v + plane);
    }
}

/// Labels the 6-connected components of a 0/1 mask: returns the label of each voxel
/// (0 = unset, components numbered from 1) and each component's voxel count
/// (`sizes[label - 1]`).
pub fn components(mask: &[u8], dims: [usize; 3]) -> (Vec<u32>, Vec<usize>) {
    let mut label = vec![0u32; mask.len()];
    let mut sizes = Vec::new();
    let mut stack: Vec<usize> = Vec::new();
    for seed in 0..mask.len() {
        if mask[seed] == 0 || label[seed] != 0 {
            continue;
        }
        let id = sizes.len() as u32 + 1;
        let mut size = 0usize;
        label[seed] = id;
        stack.push(seed);
        while let Some(v) = stack.pop() {
            size += 1;
            neighbours6(v, dims, |u| {
                if mask[u] != 0 && label[u] == 0 {
                    label[u] = id;
                    stack.push(u);
                }
            });
        }
        sizes.push(size);
    }
    (label, sizes)
}

/// The largest 6-connected component of a mask (empty mask -> empty result).
pub fn largest_component(mask: &[u8], dims: [usize; 3]) -> Vec<u8> {
    let (label, sizes) = components(mask, dims);
    let Some(best) = (0..sizes.len()).max_by_key(|&i| sizes[i]) else {
        return vec![0; mask.len()];
    };
    let id = best as u32 + 1;
    label.iter().map(|&l| (l == id) as u8).collect()
}

/// Keeps the 6-connected components of at least `min_voxels` voxels.
pub fn keep_components(mask: &[u8], dims: [usize; 3], min_voxels: usize) -> Vec<u8> {
    let (label, sizes) = components(mask, dims);
    label
        .iter()
        .map(|&l| (l != 0 && sizes[l as usize - 1] >= min_voxels) as u8)
        .collect()
}

/// Fills holes slice by slice (k planes): unset voxels not 4-connected to the border
/// of their slice are set.
pub fn fill_holes_2d(mask: &mut [u8], dims: [usize; 3]) {
    let (nx, ny) = (dims[0], dims[1]);
    mask.par_chunks_mut(nx * ny).for_each(|s| {
        let mut outside = vec![false; nx * ny];
        let mut stack = Vec::new();
        for i in 0..nx {
            stack.push(i);
            stack.push((ny - 1) * nx + i);
        }
        for j in 0..ny {
            stack.push(j * nx);
            stack.push(j * nx + nx - 1);
        }
        while let Some(v) = stack.pop() {
            if outside[v] || s[v] != 0 {
                continue;
            }
            outside[v] = true;
            let (i, j) = (v % nx, v / nx);
            if i > 0 {
                stack.push(v - 1);
            }
            if i + 1 < nx {
                stack.push(v + 1);
            }
            if j > 0 {
                stack.push(v - nx);
            }
            if j + 1 < ny {
                stack.push(v + nx);
            }
        }
        for (v, o) in s.iter_mut().zip(&outside) {
            if !*o {
                *v = 1;
            }
        }
    });
}

/// 1D squared distance transform (Felzenszwalb & Huttenlocher) of `f` sampled at
/// spacing `h`, in place.
fn dt1(f: &mut [f32], h: f32, v: &mut Vec<usize>, z: &mut Vec<f32>, out: &mut Vec<f32>) {
    let n = f.len();
    v.clear();
    z.clear();
    out.clear();
    out.resize(n, 0.0);
    let h2 = h * h;
    let mut first = None;
    for (q, &fq) in f.iter().enumerate() {
        if fq.is_finite() {
            first = Some(q);
            break;
        }
    }
    let Some(q0) = first else { return };
    v.push(q0);
    z.push(f32::NEG_INFINITY);
    z.push(f32::INFINITY);
    for q in q0 + 1..n {
        if !f[q].is_finite() {
            continue;
        }
        loop {
            let p = *v.last().unwrap_or(&q0);
            let (qf, pf) = (q as f32, p as f32);
            let s = ((f[q] + h2 * qf * qf) - (f[p] + h2 * pf * pf)) / (2.0 * h2 * (qf - pf));
            if s <= z[z.len() - 2] && v.len() > 1 {
                v.pop();
                z.pop();
                continue;
            }
            if s <= z[z.len() - 2] {
                // The only parabola is dominated: replace it.
                v.pop();
                z.pop();
                v.push(q);
                z.push(f32::INFINITY);
                break;
            }
            let last = z.len() - 1;
            z[last] = s;
            v.push(q);
            z.push(f32::INFINITY);
            break;
        }
    }
    let mut k = 0;
    for (q, o) in out.iter_mut().enumerate() {
        while z[k + 1] < q as f32 {
            k += 1;
        }
        let d = (q as f32 - v[k] as f32) * h;
        *o = d * d + f[v[k]];
    }
    f.copy_from_slice(out);
}

/// Exact Euclidean distance (mm) from each voxel centre to the nearest set voxel centre
/// of `mask`, with anisotropic `spacing` (mm); infinite when the mask is empty.
pub fn distance_transform(mask: &[u8], dims: [usize; 3], spacing: [f64; 3]) -> Vec<f32> {
    let mut d: Vec<f32> = mask
        .iter()
        .map(|&m| if m != 0 { 0.0 } else { f32::INFINITY })
        .collect();
    let (nx, ny, nz) = (dims[0], dims[1], dims[2]);
    // Along i: contiguous rows.
    d.par_chunks_mut(nx).for_each(|row| {
        let (mut v, mut z, mut o) = (Vec::new(), Vec::new(), Vec::new());
        dt1(row, spacing[0] as f32, &mut v, &mut z, &mut o);
    });
    // Along j: per k plane.
    d.par_chunks_mut(nx * ny).for_each(|pl| {
        let (mut v, mut z, mut o) = (Vec::new(), Vec::new(), Vec::new());
        let mut line = vec![0f32; ny];
        for i in 0..nx {
            for j in 0..ny {
                line[j] = pl[j * nx + i];
            }
            dt1(&mut line, spacing[1] as f32, &mut v, &mut z, &mut o);
            for j in 0..ny {
                pl[j * nx + i] = line[j];
            }
        }
    });
    // Along k: transpose into columns, transform, write back.
    if nz > 1 {
        let plane = nx * ny;
        let mut cols = vec![0f32; d.len()];
        cols.par_chunks_mut(nz).enumerate().for_each(|(c, col)| {
            for k in 0..nz {
                col[k] = d[c + k * plane];
            }
            let (mut v, mut z, mut o) = (Vec::new(), Vec::new(), Vec::new());
            dt1(col, spacing[2] as f32, &mut v, &mut z, &mut o);
        });
        d.par_chunks_mut(plane).enumerate().for_each(|(k, pl)| {
            for (c, x) in pl.iter_mut().enumerate() {
                *x = cols[c * nz + k];
            }
        });
    }
    d.iter().map(|x| x.sqrt()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distance_transform_is_exact_on_a_brute_force_check() {
        let dims = [9, 7, 5];
        let sp = [1.0, 1.5, 2.5];
        let mut m = vec![0u8; 9 * 7 * 5];
        for &(i, j, k) in &[(1, 1, 1), (7, 5, 3), (4, 0, 4)] {
            m[(k * 7 + j) * 9 + i] = 1;
        }
        let d = distance_transform(&m, dims, sp);
        for k in 0..5 {
            for j in 0..7 {
                for i in 0..9 {
                    let mut best = f64::INFINITY;
                    for &(a, b, c) in &[(1, 1, 1), (7, 5, 3), (4, 0, 4)] {
                        let e = (((i as f64 - a as f64) * sp[0]).powi(2)
                            + ((j as f64 - b as f64) * sp[1]).powi(2)
                            + ((k as f64 - c as f64) * sp[2]).powi(2))
                        .sqrt();
                        best = best.min(e);
                    }
                    let got = d[(k * 7 + j) * 9 + i] as f64;
                    assert!((got - best).abs() < 1e-4, "{i} {j} {k}: {got} vs {best}");
                }
            }
        }
    }

    #[test]
    fn erosion_dilation_components_and_fill() {
        let dims = [12, 12, 3];
        let mut m = vec![0u8; 12 * 12 * 3];
        // A 6x6x3 block and a separate voxel.
        for k in 0..3 {
            for j in 2..8 {
                for i in 2..8 {
                    m[(k * 12 + j) * 12 + i] = 1;
                }
            }
        }
        m[11] = 1;
        let (_, sizes) = components(&m, dims);
        assert_eq!(sizes.len(), 2);
        let big = largest_component(&m, dims);
        assert_eq!(big.iter().filter(|&&v| v == 1).count(), 108);
        let e = box_filter(&big, dims, [1, 1, 0], true);
        assert_eq!(e.iter().filter(|&&v| v == 1).count(), 16 * 3);
        let d = box_filter(&e, dims, [1, 1, 0], false);
        assert_eq!(d, big);
        // A ring with a hole is filled.
        let mut ring = big.clone();
        for k in 0..3 {
            for j in 4..6 {
                for i in 4..6 {
                    ring[(k * 12 + j) * 12 + i] = 0;
                }
            }
        }
        fill_holes_2d(&mut ring, dims);
        assert_eq!(ring, big);
        // Along z.
        let ez = box_filter(&big, dims, [0, 0, 1], true);
        assert_eq!(ez.iter().filter(|&&v| v == 1).count(), 36);
    }
}
