//! Small, deterministic SVG figures: line charts (precision–recall curves) and top-down room
//! plans with skeleton detections. Hand-written SVG so the bytes depend only on the data.

use std::fmt::Write as _;

/// Colours for series, colour-blind-safe (Okabe–Ito), then greys.
pub const PALETTE: [&str; 8] = [
    "#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000", "#999999",
];

/// Escape text for XML.
pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// One line series.
pub struct Series {
    /// Legend label.
    pub label: String,
    /// (x, y) points in data units.
    pub points: Vec<(f64, f64)>,
}

/// A line chart on [0, 1] × [0, 1] with axes, grid, labels and a legend.
pub fn unit_line_chart(title: &str, xlabel: &str, ylabel: &str, series: &[Series]) -> String {
    let (w, h) = (600.0, 380.0);
    let (l, r, t, b) = (56.0, 230.0, 34.0, 46.0);
    let (pw, ph) = (w - l - r, h - t - b);
    let px = |x: f64| l + x.clamp(0.0, 1.0) * pw;
    let py = |y: f64| t + (1.0 - y.clamp(0.0, 1.0)) * ph;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = write!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = write!(
        s,
        r#"<text x="{}" y="20" font-size="14" font-weight="bold">{}</text>"#,
        l,
        esc(title)
    );
    for k in 0..=10 {
        let v = f64::from(k) / 10.0;
        let _ = write!(
            s,
            r##"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#e5e5e5"/><line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#e5e5e5"/>"##,
            px(v),
            py(0.0),
            px(v),
            py(1.0),
            px(0.0),
            py(v),
            px(1.0),
            py(v)
        );
        if k % 2 == 0 {
            let _ = write!(
                s,
                r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{v:.1}</text>"#,
                px(v),
                py(0.0) + 16.0
            );
            let _ = write!(
                s,
                r#"<text x="{:.1}" y="{:.1}" text-anchor="end">{v:.1}</text>"#,
                px(0.0) - 6.0,
                py(v) + 4.0
            );
        }
    }
    let _ = write!(
        s,
        r##"<rect x="{l}" y="{t}" width="{pw}" height="{ph}" fill="none" stroke="#333"/><text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text><text transform="translate(16 {:.1}) rotate(-90)" text-anchor="middle">{}</text>"##,
        l + pw / 2.0,
        h - 10.0,
        esc(xlabel),
        t + ph / 2.0,
        esc(ylabel)
    );
    for (k, se) in series.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        if !se.points.is_empty() {
            let pts: Vec<String> = se
                .points
                .iter()
                .map(|(x, y)| format!("{:.1},{:.1}", px(*x), py(*y)))
                .collect();
            let _ = write!(
                s,
                r#"<polyline fill="none" stroke="{c}" stroke-width="2" points="{}"/>"#,
                pts.join(" ")
            );
        }
        let ly = t + 14.0 + 20.0 * k as f64;
        let lx = w - r + 14.0;
        let _ = write!(
            s,
            r#"<line x1="{lx}" y1="{ly}" x2="{}" y2="{ly}" stroke="{c}" stroke-width="3"/><text x="{}" y="{}">{}</text>"#,
            lx + 22.0,
            lx + 28.0,
            ly + 4.0,
            esc(&se.label)
        );
    }
    s.push_str("</svg>");
    s
}

/// A top-down room plan: occupied cells, ground-truth torso positions, detections.
pub struct Plan {
    /// Title.
    pub title: String,
    /// Cell size, metres.
    pub cell_m: f64,
    /// Grid origin (x, y), metres.
    pub origin: [f64; 2],
    /// (nx, ny).
    pub dims: [usize; 2],
    /// Per cell (ix·ny + iy): 0 free, 1 obstacle, 2 furniture surface (seat/table height).
    pub cells: Vec<u8>,
    /// Per cell, a value in [0, 1] drawn as a heat map under everything else (empty: none).
    pub heat: Vec<Option<f64>>,
    /// Heat-map cells span this many grid cells (the pose grid's stride).
    pub heat_stride: usize,
    /// Ground-truth positive torso positions (x, y).
    pub truth: Vec<[f64; 2]>,
    /// Detections: (x, y, θ, correct?).
    pub detections: Vec<([f64; 3], bool)>,
    /// A path drawn as a polyline (a robot's tour); empty: none.
    pub path: Vec<[f64; 2]>,
    /// What the circles with lines are, in the legend of a heat map ("" for detections).
    pub marker_label: String,
}

/// A colour on the viridis scale for t in [0, 1] (5 stops, linear between them).
pub fn viridis(t: f64) -> String {
    const STOPS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = t.clamp(0.0, 1.0) * 4.0;
    let k = (t.floor() as usize).min(3);
    let f = t - k as f64;
    let c: Vec<u8> = (0..3)
        .map(|j| (STOPS[k][j] + f * (STOPS[k + 1][j] - STOPS[k][j])).round() as u8)
        .collect();
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// A figure title broken at spaces into lines that fit `width` pixels of 14 px bold sans-serif
/// (about 7.8 px a character), each line as an SVG `<text>` from `y = 22` down, and the extra
/// height the lines after the first take. A title that fits is one line, as it always was.
fn title_lines(title: &str, x: f64, width: f64) -> (String, f64) {
    let per_line = ((width / 7.8) as usize).max(16);
    let mut lines: Vec<String> = Vec::new();
    let mut cur = String::new();
    for word in title.split(' ') {
        if !cur.is_empty() && cur.chars().count() + 1 + word.chars().count() > per_line {
            lines.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(word);
    }
    lines.push(cur);
    let mut s = String::new();
    for (k, line) in lines.iter().enumerate() {
        let _ = write!(
            s,
            r#"<text x="{x}" y="{}" font-size="14" font-weight="bold">{}</text>"#,
            22 + 17 * k,
            esc(line)
        );
    }
    (s, 17.0 * (lines.len() - 1) as f64)
}

/// Render a [`Plan`] as SVG (the S-SVM paper's Fig. 4 layout: circles for torsos, lines for the
/// direction the skeleton faces).
pub fn plan(p: &Plan) -> String {
    let ext = [p.dims[0] as f64 * p.cell_m, p.dims[1] as f64 * p.cell_m];
    let scale = 420.0 / ext[0].max(ext[1]).max(1e-6);
    let l = 20.0;
    let w = l * 2.0 + ext[0] * scale + 190.0;
    let (title, extra) = title_lines(&p.title, l, w - l - 8.0);
    let t = 36.0 + extra;
    let h = t + ext[1] * scale + 40.0;
    // y up in the room, down on screen.
    let sx = |x: f64| l + (x - p.origin[0]) * scale;
    let sy = |y: f64| t + (ext[1] - (y - p.origin[1])) * scale;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif" font-size="12">"#
    );
    let _ = write!(s, r#"<rect width="{w:.0}" height="{h:.0}" fill="white"/>"#);
    s.push_str(&title);
    let cs = p.cell_m * scale;
    for (k, h) in p.heat.iter().enumerate() {
        if let Some(h) = h {
            let (ix, iy) = (k / p.dims[1], k % p.dims[1]);
            let x = p.origin[0] + ix as f64 * p.cell_m;
            let st = p.heat_stride.max(1) as f64;
            let y = p.origin[1] + (iy as f64 + st) * p.cell_m;
            let _ = write!(
                s,
                r#"<rect x="{:.1}" y="{:.1}" width="{:.2}" height="{:.2}" fill="{}"/>"#,
                sx(x),
                sy(y),
                st * cs + 0.3,
                st * cs + 0.3,
                viridis(*h)
            );
        }
    }
    for ix in 0..p.dims[0] {
        for iy in 0..p.dims[1] {
            let v = p.cells[ix * p.dims[1] + iy];
            if v == 0 {
                continue;
            }
            let fill = if v == 2 { "#8c8c8c" } else { "#cfcfcf" };
            let x = p.origin[0] + ix as f64 * p.cell_m;
            let y = p.origin[1] + (iy + 1) as f64 * p.cell_m;
            let _ = write!(
                s,
                r#"<rect x="{:.1}" y="{:.1}" width="{:.2}" height="{:.2}" fill="{fill}"/>"#,
                sx(x),
                sy(y),
                cs + 0.3,
                cs + 0.3
            );
        }
    }
    let _ = write!(
        s,
        r##"<rect x="{l}" y="{t}" width="{:.1}" height="{:.1}" fill="none" stroke="#333"/>"##,
        ext[0] * scale,
        ext[1] * scale
    );
    if p.path.len() > 1 {
        let pts: Vec<String> = p
            .path
            .iter()
            .map(|q| format!("{:.1},{:.1}", sx(q[0]), sy(q[1])))
            .collect();
        let _ = write!(
            s,
            r##"<polyline fill="none" stroke="#CC79A7" stroke-width="2" stroke-dasharray="6 3" points="{}"/>"##,
            pts.join(" ")
        );
        let (x0, y0) = (sx(p.path[0][0]), sy(p.path[0][1]));
        let _ = write!(
            s,
            r##"<rect x="{:.1}" y="{:.1}" width="8" height="8" fill="#CC79A7"/>"##,
            x0 - 4.0,
            y0 - 4.0
        );
    }
    for q in &p.truth {
        let _ = write!(
            s,
            r##"<rect x="{:.1}" y="{:.1}" width="5" height="5" fill="#009E73" opacity="0.8"/>"##,
            sx(q[0]) - 2.5,
            sy(q[1]) - 2.5
        );
    }
    for (d, ok) in &p.detections {
        let c = if *ok { "#0072B2" } else { "#D55E00" };
        let (cx, cy) = (sx(d[0]), sy(d[1]));
        let (fx, fy) = crate::core::geom::facing(d[2]);
        let r = 0.12 * scale;
        let _ = write!(
            s,
            r#"<circle cx="{cx:.1}" cy="{cy:.1}" r="{r:.1}" fill="none" stroke="{c}" stroke-width="1.5"/><line x1="{cx:.1}" y1="{cy:.1}" x2="{:.1}" y2="{:.1}" stroke="{c}" stroke-width="1.5"/>"#,
            cx + fx * 0.3 * scale,
            cy - fy * 0.3 * scale
        );
    }
    let lx = l + ext[0] * scale + 16.0;
    let (low, high) = (viridis(0.0), viridis(1.0));
    let items: Vec<(&str, &str)> = if p.heat.is_empty() {
        vec![
            ("#cfcfcf", "obstacle"),
            ("#8c8c8c", "seat / table surface"),
            ("#009E73", "labelled torso"),
            ("#0072B2", "detection, correct"),
            ("#D55E00", "detection, wrong"),
        ]
    } else {
        vec![
            ("#cfcfcf", "obstacle"),
            (low.as_str(), "lowest score in the room"),
            (high.as_str(), "highest score"),
            (
                "#0072B2",
                if p.marker_label.is_empty() {
                    "detection (after NMS)"
                } else {
                    p.marker_label.as_str()
                },
            ),
        ]
    };
    let mut items = items;
    if p.path.len() > 1 {
        items.push(("#CC79A7", "tour (from the square)"));
    }
    for (k, (c, label)) in items.iter().enumerate() {
        let y = t + 10.0 + 20.0 * k as f64;
        let _ = write!(
            s,
            r#"<rect x="{lx:.1}" y="{:.1}" width="12" height="12" fill="{c}"/><text x="{:.1}" y="{:.1}">{label}</text>"#,
            y - 10.0,
            lx + 18.0,
            y
        );
    }
    let _ = write!(
        s,
        r##"<text x="{lx:.1}" y="{:.1}" fill="#333">1 m = {:.0} px</text>"##,
        t + 120.0,
        scale
    );
    s.push_str("</svg>");
    s
}

/// A 3-D view: points and skeleton polylines projected by an oblique camera.
pub struct View3d {
    /// Title.
    pub title: String,
    /// Points (x, y, z), metres.
    pub points: Vec<[f64; 3]>,
    /// Skeletons: 15 joints each and whether the detection is correct.
    pub skeletons: Vec<([[f64; 3]; 15], bool)>,
    /// Bones as joint index pairs.
    pub bones: Vec<(usize, usize)>,
}

/// Render a [`View3d`]: camera azimuth 35° and elevation 35°, orthographic, points far to near
/// shaded by height (floor faint, furniture dark, walls light), skeletons on top (blue correct,
/// vermillion wrong).
pub fn view3d(v: &View3d) -> String {
    let (az, el) = (35f64.to_radians(), 35f64.to_radians());
    let proj = |p: &[f64; 3]| -> (f64, f64, f64) {
        let (x, y, z) = (p[0], p[1], p[2]);
        let u = x * az.cos() - y * az.sin();
        let d = x * az.sin() + y * az.cos();
        let w = z * el.cos() - d * el.sin();
        let depth = d * el.cos() + z * el.sin();
        (u, -w, depth)
    };
    let all: Vec<(f64, f64, f64)> = v
        .points
        .iter()
        .map(proj)
        .chain(v.skeletons.iter().flat_map(|s| s.0.iter().map(proj)))
        .collect();
    let w = 640.0;
    let (title, extra) = title_lines(&v.title, 16.0, w - 24.0);
    let h = 460.0 + extra;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12"><rect width="{w}" height="{h}" fill="white"/>"#
    );
    s.push_str(&title);
    if all.is_empty() {
        s.push_str("</svg>");
        return s;
    }
    let (mut u0, mut u1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (u, vv, _) in &all {
        u0 = u0.min(*u);
        u1 = u1.max(*u);
        v0 = v0.min(*vv);
        v1 = v1.max(*vv);
    }
    let sc = ((w - 40.0) / (u1 - u0).max(1e-6)).min((h - extra - 60.0) / (v1 - v0).max(1e-6));
    let px = |u: f64, vv: f64| (20.0 + (u - u0) * sc, 40.0 + extra + (vv - v0) * sc);
    let mut pts: Vec<(f64, usize)> = v
        .points
        .iter()
        .enumerate()
        .map(|(i, p)| (proj(p).2, i))
        .collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    for (_, i) in pts {
        let p = &v.points[i];
        let (u, vv, _) = proj(p);
        let (x, y) = px(u, vv);
        // Floor faint, furniture dark (darker when higher), walls above 1.3 m light.
        let z = p[2];
        let g = if z < 0.08 {
            228.0
        } else if z < 1.3 {
            150.0 - 90.0 * (z / 1.3)
        } else {
            200.0
        } as u8;
        let _ = write!(
            s,
            r#"<rect x="{x:.1}" y="{y:.1}" width="2" height="2" fill="rgb({g},{g},{g})"/>"#
        );
    }
    for (joints, ok) in &v.skeletons {
        let c = if *ok { "#0072B2" } else { "#D55E00" };
        for (a, b) in &v.bones {
            let (ua, va, _) = proj(&joints[*a]);
            let (ub, vb, _) = proj(&joints[*b]);
            let (xa, ya) = px(ua, va);
            let (xb, yb) = px(ub, vb);
            let _ = write!(
                s,
                r#"<line x1="{xa:.1}" y1="{ya:.1}" x2="{xb:.1}" y2="{yb:.1}" stroke="{c}" stroke-width="2.2" stroke-linecap="round"/>"#
            );
        }
    }
    s.push_str("</svg>");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_titles_wrap_at_spaces_and_short_ones_stay_one_line() {
        let (one, extra) = title_lines("room & plan", 20.0, 600.0);
        assert_eq!(
            one,
            r#"<text x="20" y="22" font-size="14" font-weight="bold">room &amp; plan</text>"#
        );
        assert_eq!(extra, 0.0);
        let long = "sitting_relaxing — office.office1_frames6_tfchain_ps32_zstd, gradient_boosting \
                    (final model): best score per cell";
        let (s, extra) = title_lines(long, 20.0, 400.0);
        let lines: Vec<&str> = s
            .split("</text>")
            .filter(|l| !l.is_empty())
            .map(|l| l.rsplit('>').next().unwrap())
            .collect();
        assert!(lines.len() >= 2, "{s}");
        assert_eq!(extra, 17.0 * (lines.len() - 1) as f64);
        assert!(lines.iter().all(|l| l.chars().count() <= 51), "{lines:?}");
        assert_eq!(lines.join(" "), long);
        assert!(s.contains(r#"y="39""#));
        // The plan grows by the extra lines.
        let p = |title: &str| Plan {
            title: title.into(),
            cell_m: 0.1,
            origin: [0.0, 0.0],
            dims: [10, 10],
            cells: vec![0; 100],
            heat: vec![],
            heat_stride: 1,
            truth: vec![],
            detections: vec![],
            path: vec![],
            marker_label: String::new(),
        };
        let height = |svg: &str| -> f64 {
            let h = svg.split("height=\"").nth(1).unwrap();
            h[..h.find('"').unwrap()].parse().unwrap()
        };
        assert!(height(&plan(&p(long))) > height(&plan(&p("short"))));
    }

    #[test]
    fn figures_are_well_formed_and_deterministic() {
        let series = vec![Series {
            label: "a & b".into(),
            points: vec![(0.0, 1.0), (0.5, 0.5), (1.0, 0.1)],
        }];
        let a = unit_line_chart("PR", "recall", "precision", &series);
        assert_eq!(a, unit_line_chart("PR", "recall", "precision", &series));
        assert!(a.starts_with("<svg") && a.ends_with("</svg>") && a.contains("a &amp; b"));
        let p = plan(&Plan {
            title: "room".into(),
            cell_m: 0.1,
            origin: [0.0, 0.0],
            dims: [3, 2],
            cells: vec![0, 1, 2, 0, 0, 1],
            heat: vec![],
            heat_stride: 1,
            truth: vec![[0.1, 0.1]],
            detections: vec![([0.15, 0.1, 0.0], true)],
            path: vec![],
            marker_label: String::new(),
        });
        // Background and frame, 3 occupied cells, 1 labelled torso, 5 legend swatches.
        assert_eq!(p.matches("<rect").count(), 2 + 3 + 1 + 5);
        assert!(p.contains("<circle") && p.contains("<line"));
        assert_eq!(
            (viridis(0.0).as_str(), viridis(1.0).as_str()),
            ("#440154", "#fde725")
        );
    }
}
