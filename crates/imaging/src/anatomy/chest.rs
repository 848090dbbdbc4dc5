//! The structures of the chest found by region growing and by position: airways,
//! mediastinum, emphysema and bullae, sternum and ITA corridor, scapulae, spinal canal
//! and intercostal bundles.

use super::grid::{Axial, bbox, components_2d, in_box};
use super::options::AnatomyOptions;
use crate::morph::{box_filter, fill_holes_2d, keep_components};
use crate::segment::Segmentation;
use crate::volume::Volume;
use rayon::prelude::*;

pub(super) fn airways(
    ct: &Volume,
    ax: &Axial,
    body: &[u8],
    mid: &[f64],
    o: &AnatomyOptions,
) -> (Vec<u8>, Option<String>) {
    let [nx, ny, nz] = ax.dims;
    let plane = ax.plane();
    let cm2 = 100.0 / (ax.sp[0] * ax.sp[1]);
    let air: Vec<u8> = ct
        .data
        .par_iter()
        .zip(body)
        .map(|(&v, &b)| (b == 1 && v < o.airway_hu && v > -1500.0) as u8)
        .collect();
    let mut out = vec![0u8; ct.data.len()];
    // Slices from the head down.
    let order: Vec<usize> = if ax.kz > 0.0 {
        (0..nz).rev().collect()
    } else {
        (0..nz).collect()
    };
    let candidates = |k: usize| -> Vec<Vec<usize>> {
        let s = &air[k * plane..(k + 1) * plane];
        let (lab, sizes) = components_2d(s, nx, ny);
        let mut groups: Vec<Vec<usize>> = vec![Vec::new(); sizes.len()];
        for (p, &l) in lab.iter().enumerate() {
            if l > 0 {
                groups[l as usize - 1].push(p);
            }
        }
        groups
            .into_iter()
            .filter(|g| {
                let area = g.len() as f64 / cm2;
                let cx = g.iter().map(|p| ax.x(p % nx)).sum::<f64>() / g.len() as f64;
                (0.8..=8.0).contains(&area) && (cx - mid[k]).abs() < 25.0
            })
            .collect()
    };
    // The seed: a compact midline air region on three consecutive slices.
    let mut seed = None;
    for w in order.windows(3) {
        let c: Vec<Vec<Vec<usize>>> = w.iter().map(|&k| candidates(k)).collect();
        if c.iter().all(|v| v.len() == 1) {
            seed = Some((w[0], c[0][0].clone()));
            break;
        }
    }
    let Some((k0, region)) = seed else {
        return (
            out,
            Some("airways: no trachea found (no compact midline air region)".into()),
        );
    };
    for &p in &region {
        out[k0 * plane + p] = 1;
    }
    let start = order.iter().position(|&k| k == k0).unwrap_or(0);
    let mut prev: Vec<u8> = out[k0 * plane..(k0 + 1) * plane].to_vec();
    let max_slices = (250.0 / ax.sp[2]).ceil() as usize;
    for &k in order.iter().skip(start + 1).take(max_slices) {
        let s = &air[k * plane..(k + 1) * plane];
        let (lab, sizes) = components_2d(s, nx, ny);
        let grown = box_filter(&prev, [nx, ny, 1], [1, 1, 0], false);
        // Each component's overlap with the airway above.
        let mut overlap = vec![0usize; sizes.len()];
        for p in 0..plane {
            if lab[p] > 0 && grown[p] == 1 {
                overlap[lab[p] as usize - 1] += 1;
            }
        }
        let parent_area = |_c: usize| prev.iter().filter(|&&v| v == 1).count();
        let mut next = vec![0u8; plane];
        let mut any = false;
        for (c, &n) in sizes.iter().enumerate() {
            if overlap[c] == 0 {
                continue;
            }
            // Leak: much larger than what it grew from.
            if n as f64 > 2.5 * parent_area(c) as f64 + 2.0 * cm2 {
                continue;
            }
            for p in 0..plane {
                if lab[p] as usize == c + 1 {
                    next[p] = 1;
                }
            }
            any = true;
        }
        if !any {
            break;
        }
        out[k * plane..(k + 1) * plane].copy_from_slice(&next);
        prev = next;
    }
    (out, None)
}

pub(super) fn mediastinum(
    ax: &Axial,
    seg: &Segmentation,
    field: &[u8],
    airways: &[u8],
    mid: &[f64],
    o: &AnatomyOptions,
) -> Vec<u8> {
    let [nx, ny, _] = ax.dims;
    let plane = ax.plane();
    let body = &seg.body.data;
    let bone = &seg.bone.data;
    // Distance from the skin, in-plane: body eroded by the chest wall.
    let inner = box_filter(body, ax.dims, ax.r(o.chest_wall_mm), true);
    let mut out = vec![0u8; body.len()];
    out.par_chunks_mut(plane).enumerate().for_each(|(k, s)| {
        let m = mid[k];
        if !m.is_finite() {
            return;
        }
        let off = k * plane;
        let mut cols = vec![false; nx];
        for j in 0..ny {
            let (mut right, mut left) = (None::<usize>, None::<usize>);
            for i in 0..nx {
                if field[off + j * nx + i] == 1 {
                    if ax.x(i) < m {
                        right = Some(match right {
                            Some(r) if ax.x(r) > ax.x(i) => r,
                            _ => i,
                        });
                    } else if left.is_none_or(|l| ax.x(i) < ax.x(l)) {
                        left = Some(i);
                    }
                }
            }
            let (Some(r), Some(l)) = (right, left) else {
                continue;
            };
            let (lo, hi) = if r < l { (r, l) } else { (l, r) };
            for (i, col) in cols.iter_mut().enumerate().take(hi).skip(lo + 1) {
                let p = j * nx + i;
                if body[off + p] == 1 && field[off + p] == 0 && bone[off + p] == 0 {
                    s[p] = 1;
                    *col = true;
                }
            }
        }
        // Forward to the chest wall or bone and back to bone, column by column.
        for i in (0..nx).filter(|&i| cols[i]) {
            let rows: Vec<usize> = (0..ny).filter(|&j| s[j * nx + i] == 1).collect();
            let (Some(&a), Some(&b)) = (rows.first(), rows.last()) else {
                continue;
            };
            let mut grow = |range: Box<dyn Iterator<Item = usize>>| {
                for j in range {
                    let p = off + j * nx + i;
                    if bone[p] == 1 || inner[p] == 0 || field[p] == 1 {
                        break;
                    }
                    s[j * nx + i] = 1;
                }
            };
            grow(Box::new((0..a).rev()));
            grow(Box::new(b + 1..ny));
        }
    });
    // The tissue around the airways (superior mediastinum, root of the neck).
    let around = box_filter(airways, ax.dims, ax.r(o.peritracheal_mm), false);
    out.par_iter_mut().enumerate().for_each(|(p, v)| {
        if around[p] == 1 && body[p] == 1 && field[p] == 0 && bone[p] == 0 {
            *v = 1;
        }
        if airways[p] == 1 {
            *v = 0;
        }
    });
    out
}

pub(super) fn emphysema(
    ct: &Volume,
    ax: &Axial,
    field: &[u8],
    airways: &[u8],
    o: &AnatomyOptions,
) -> (Vec<u8>, Vec<u8>) {
    let near_airway = match bbox(airways, ax.dims, [3, 3, 2]) {
        Some(b) => in_box(airways, ax.dims, &b, |m, d| {
            box_filter(m, d, [2, 2, 1], false)
        }),
        None => vec![0u8; airways.len()],
    };
    let emph: Vec<u8> = ct
        .data
        .par_iter()
        .enumerate()
        .map(|(p, &v)| {
            (field[p] == 1 && near_airway[p] == 0 && v < o.emphysema_hu && v > -1500.0) as u8
        })
        .collect();
    let min = (o.bulla_min_ml / ax.vox_ml()).ceil() as usize;
    let bullae = match bbox(field, ax.dims, [1, 1, 1]) {
        Some(b) => in_box(&emph, ax.dims, &b, |m, d| keep_components(m, d, min)),
        None => vec![0u8; emph.len()],
    };
    (emph, bullae)
}

pub(super) fn sternum_and_ita(
    ax: &Axial,
    seg: &Segmentation,
    field: &[u8],
    mid: &[f64],
    o: &AnatomyOptions,
) -> (Vec<u8>, Vec<u8>) {
    let [nx, ny, _] = ax.dims;
    let plane = ax.plane();
    let (body, bone) = (&seg.body.data, &seg.bone.data);
    // Anterior = toward smaller LPS y.
    let ant = |j: usize| ax.y(j);
    let mut sternum = vec![0u8; body.len()];
    let mut ita = vec![0u8; body.len()];
    // Rows from the front (smallest LPS y) back.
    let front_to_back: Vec<usize> = if ax.dy > 0.0 {
        (0..ny).collect()
    } else {
        (0..ny).rev().collect()
    };
    sternum
        .par_chunks_mut(plane)
        .zip(ita.par_chunks_mut(plane))
        .enumerate()
        .for_each(|(k, (st, it))| {
            let m = mid[k];
            let off = k * plane;
            if !m.is_finite() || !field[off..off + plane].contains(&1) {
                return;
            }
            // The lungs' most anterior y.
            let front = (0..plane)
                .filter(|&p| field[off + p] == 1)
                .map(|p| ant(p / nx))
                .fold(f64::INFINITY, f64::min);
            let mut half = 0.0f64;
            for p in 0..plane {
                let (x, y) = (ax.x(p % nx), ant(p / nx));
                if bone[off + p] == 1 && (x - m).abs() < 30.0 && y < front + 10.0 {
                    st[p] = 1;
                    half = half.max((x - m).abs());
                }
            }
            let edge = if half > 0.0 { half } else { 15.0 };
            for i in 0..nx {
                let dx = (ax.x(i) - m).abs();
                if dx < edge || dx > edge + o.ita_width_mm {
                    continue;
                }
                // From the skin inward to the lung field, at most 40 mm.
                let mut skin_y = None;
                for &j in &front_to_back {
                    let p = j * nx + i;
                    if body[off + p] == 0 {
                        continue;
                    }
                    let y = ant(j);
                    let s = *skin_y.get_or_insert(y);
                    if field[off + p] == 1 || y - s > 40.0 {
                        break;
                    }
                    if bone[off + p] == 0 {
                        it[p] = 1;
                    }
                }
            }
        });
    (sternum, ita)
}

pub(super) fn bones(
    ax: &Axial,
    seg: &Segmentation,
    field: &[u8],
    sternum: &[u8],
    mid: &[f64],
    o: &AnatomyOptions,
) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let [nx, ny, nz] = ax.dims;
    let plane = ax.plane();
    let (body, bone) = (&seg.body.data, &seg.bone.data);
    let r35 = ax.r(35.0);
    let (near12, near35) = match bbox(field, ax.dims, [r35[0] + 1, r35[1] + 1, 0]) {
        Some(b) => (
            in_box(field, ax.dims, &b, |m, d| {
                box_filter(m, d, ax.r(12.0), false)
            }),
            in_box(field, ax.dims, &b, |m, d| box_filter(m, d, r35, false)),
        ),
        None => (vec![0u8; field.len()], vec![0u8; field.len()]),
    };
    // The lungs' centre y per slice.
    let centre: Vec<f64> = field
        .par_chunks(plane)
        .map(|s| {
            let (mut sum, mut n) = (0.0, 0usize);
            for (p, &v) in s.iter().enumerate() {
                if v == 1 {
                    sum += ax.y(p / nx);
                    n += 1;
                }
            }
            if n > 0 { sum / n as f64 } else { f64::NAN }
        })
        .collect();
    let n = body.len();
    // 1 scapula, 2 posterior midline bone, 3 rib.
    let class: Vec<u8> = (0..n)
        .into_par_iter()
        .map(|p| {
            if bone[p] == 0 {
                return 0;
            }
            let k = p / plane;
            let (x, y) = (ax.x(p % nx), ax.y(p % plane / nx));
            let (m, c) = (mid[k], centre[k]);
            if !m.is_finite() {
                return 0;
            }
            let dx = (x - m).abs();
            if c.is_finite() && y > c && dx > 50.0 && near12[p] == 0 {
                1
            } else if c.is_finite() && y > c && dx < 30.0 {
                2
            } else if near35[p] == 1 && dx > 30.0 && sternum[p] == 0 {
                3
            } else {
                0
            }
        })
        .collect();
    let pick = |c: u8| -> Vec<u8> { class.par_iter().map(|&v| (v == c) as u8).collect() };
    let (scap, spine_bone, ribs) = (pick(1), pick(2), pick(3));
    // The canal: holes of the posterior midline bone.
    let mut filled = spine_bone.clone();
    fill_holes_2d(&mut filled, ax.dims);
    let holes: Vec<u8> = filled
        .iter()
        .zip(&spine_bone)
        .zip(body)
        .map(|((f, s), b)| (*f == 1 && *s == 0 && *b == 1) as u8)
        .collect();
    let min = (30.0 / (ax.sp[0] * ax.sp[1])).ceil() as usize;
    let mut canal = vec![0u8; n];
    canal.par_chunks_mut(plane).enumerate().for_each(|(k, s)| {
        let h = &holes[k * plane..(k + 1) * plane];
        let (lab, sizes) = components_2d(h, nx, ny);
        for (p, &l) in lab.iter().enumerate() {
            if l > 0 && sizes[l as usize - 1] >= min {
                s[p] = 1;
            }
        }
    });
    // Intercostal bundles: soft tissue up to intercostal_mm toward the feet of a rib.
    let steps = (o.intercostal_mm / ax.sp[2]).ceil().max(1.0) as i64;
    let down: i64 = if ax.kz > 0.0 { -1 } else { 1 };
    // A voxel is bundle when a rib lies within `steps` slices above it (toward the
    // head) with no bone between.
    let mut bundles = vec![0u8; n];
    bundles
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(k, out)| {
            for (p, o) in out.iter_mut().enumerate() {
                let q = k * plane + p;
                if bone[q] == 1 || body[q] == 0 || field[q] == 1 {
                    continue;
                }
                for t in 1..=steps {
                    let kk = k as i64 - down * t;
                    if kk < 0 || kk >= nz as i64 {
                        break;
                    }
                    let r = kk as usize * plane + p;
                    if ribs[r] == 1 {
                        *o = 1;
                        break;
                    }
                    if bone[r] == 1 {
                        break;
                    }
                }
            }
        });
    (scap, canal, bundles)
}
