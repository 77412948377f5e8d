//! A PNG of one episode: the street graph around it in grey, the gold route in green, the
//! agent's path in red (drawn on top, thinner), the start in blue, the target in orange and
//! the agent's stop as a red square; a title, a legend and a scale bar in metres.
use std::path::Path;

use image::{Rgb, RgbImage};

use super::error::{NavError, NavResult};
use super::glyphs::{draw_text, fill_rect, text_width, GLYPH_ROWS};
use super::graph::{PanoIdx, StreetGraph};

pub const SIZE_PX: u32 = 900;
const MARGIN_FRACTION: f64 = 0.15;
/// Metres per degree of latitude (mean Earth radius 6,371 km).
const METRES_PER_DEG: f64 = 6_371_000.0 * std::f64::consts::PI / 180.0;
pub const TEXT_SCALE: u32 = 2;

pub const GOLD: Rgb<u8> = Rgb([30, 160, 60]);
pub const AGENT: Rgb<u8> = Rgb([210, 40, 40]);
pub const START: Rgb<u8> = Rgb([40, 80, 220]);
pub const TARGET: Rgb<u8> = Rgb([240, 150, 0]);
pub const INK: Rgb<u8> = Rgb([20, 20, 20]);

struct View {
    min_x: f64,
    max_y: f64,
    scale: f64,
    cos_lat: f64,
}

impl View {
    fn px(&self, g: &StreetGraph, v: PanoIdx) -> (f64, f64) {
        let p = g.panorama(v);
        (
            (p.lng * self.cos_lat - self.min_x) * self.scale,
            (self.max_y - p.lat) * self.scale,
        )
    }
}

/// The title of an episode's plot: its id, TC and SPD.
pub fn episode_title(id: &str, tc: u8, spd: u32) -> String {
    format!("episode {id}  TC {tc}  SPD {spd}")
}

pub fn plot_episode(
    graph: &StreetGraph,
    gold: &[PanoIdx],
    agent: &[PanoIdx],
    title: &str,
    out: &Path,
) -> NavResult<()> {
    let all: Vec<PanoIdx> = gold.iter().chain(agent).copied().collect();
    let cos_lat = graph.panorama(all[0]).lat.to_radians().cos();
    let xs: Vec<f64> = all
        .iter()
        .map(|&v| graph.panorama(v).lng * cos_lat)
        .collect();
    let ys: Vec<f64> = all.iter().map(|&v| graph.panorama(v).lat).collect();
    let fold = |v: &[f64], f: fn(f64, f64) -> f64, init| v.iter().copied().fold(init, f);
    let (mut x0, mut x1) = (fold(&xs, f64::min, f64::MAX), fold(&xs, f64::max, f64::MIN));
    let (mut y0, mut y1) = (fold(&ys, f64::min, f64::MAX), fold(&ys, f64::max, f64::MIN));
    let span = (x1 - x0).max(y1 - y0).max(1e-4) * (1.0 + 2.0 * MARGIN_FRACTION);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    (x0, x1, y0, y1) = (
        cx - span / 2.0,
        cx + span / 2.0,
        cy - span / 2.0,
        cy + span / 2.0,
    );
    let view = View {
        min_x: x0,
        max_y: y1,
        scale: SIZE_PX as f64 / span,
        cos_lat,
    };
    let mut img = RgbImage::from_pixel(SIZE_PX, SIZE_PX, Rgb([255, 255, 255]));
    for v in 0..graph.len() as PanoIdx {
        let p = graph.panorama(v);
        let x = p.lng * cos_lat;
        if x < x0 || x > x1 || p.lat < y0 || p.lat > y1 {
            continue;
        }
        for e in graph.out_edges(v) {
            line(
                &mut img,
                view.px(graph, v),
                view.px(graph, e.target),
                1,
                Rgb([190, 190, 190]),
            );
        }
    }
    draw_path(&mut img, &view, graph, gold, 4, GOLD);
    draw_path(&mut img, &view, graph, agent, 2, AGENT);
    // The stop under the start and target, larger, so a stop on either leaves both visible.
    dot(&mut img, view.px(graph, *agent.last().unwrap()), 13, AGENT);
    dot(&mut img, view.px(graph, gold[0]), 7, START);
    dot(&mut img, view.px(graph, *gold.last().unwrap()), 7, TARGET);
    annotate(&mut img, title, span * METRES_PER_DEG / SIZE_PX as f64);
    img.save(out).map_err(|e| NavError::Output {
        path: out.to_path_buf(),
        why: e.to_string(),
    })
}

/// The title band, the legend (top left) and a scale bar (bottom right) of a round length
/// near a fifth of the width.
fn annotate(img: &mut RgbImage, title: &str, metres_per_px: f64) {
    let line_h = GLYPH_ROWS * TEXT_SCALE + 8;
    let white = Rgb([255, 255, 255]);
    fill_rect(img, 0, 0, SIZE_PX, line_h + 8, white);
    draw_text(img, 10, 8, title, TEXT_SCALE, INK);
    let items: [(&str, Rgb<u8>, bool); 5] = [
        ("gold route", GOLD, true),
        ("agent path", AGENT, true),
        ("start", START, false),
        ("target", TARGET, false),
        ("agent stop", AGENT, false),
    ];
    let top = line_h + 14;
    let width = 44 + text_width("agent path", TEXT_SCALE);
    fill_rect(
        img,
        10,
        top,
        10 + width,
        top + line_h * items.len() as u32 + 8,
        white,
    );
    for (i, (name, c, is_line)) in items.iter().enumerate() {
        let y = top + 6 + i as u32 * line_h;
        let mid = (y + GLYPH_ROWS * TEXT_SCALE / 2) as f64;
        if *is_line {
            line(img, (18.0, mid), (40.0, mid), 4, *c);
        } else {
            dot(img, (29.0, mid), 9, *c);
        }
        draw_text(img, 50, y, name, TEXT_SCALE, INK);
    }
    let want_m = SIZE_PX as f64 / 5.0 * metres_per_px;
    let step = 10f64.powf(want_m.log10().floor());
    let bar_m = [5.0, 2.0, 1.0]
        .iter()
        .map(|m| m * step)
        .find(|&v| v <= want_m)
        .unwrap_or(step);
    let bar_px = (bar_m / metres_per_px).round() as u32;
    let label = format!("{bar_m} m");
    let (x1, y) = (SIZE_PX - 20, SIZE_PX - 20);
    let x0 = x1 - bar_px;
    fill_rect(img, x0 - 8, y - line_h - 12, x1 + 8, y + 8, white);
    fill_rect(img, x0, y - 2, x1, y + 1, INK);
    fill_rect(img, x0, y - 10, x0 + 3, y + 1, INK);
    fill_rect(img, x1 - 3, y - 10, x1, y + 1, INK);
    let tw = text_width(&label, TEXT_SCALE);
    draw_text(
        img,
        x0 + bar_px / 2 - tw / 2,
        y - line_h - 6,
        &label,
        TEXT_SCALE,
        INK,
    );
}

fn draw_path(
    img: &mut RgbImage,
    view: &View,
    g: &StreetGraph,
    path: &[PanoIdx],
    width: i64,
    c: Rgb<u8>,
) {
    for w in path.windows(2) {
        line(img, view.px(g, w[0]), view.px(g, w[1]), width, c);
    }
    if path.len() == 1 {
        dot(img, view.px(g, path[0]), width, c);
    }
}

pub(crate) fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), width: i64, c: Rgb<u8>) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        dot(
            img,
            (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t),
            width,
            c,
        );
    }
}

pub(crate) fn dot(img: &mut RgbImage, p: (f64, f64), width: i64, c: Rgb<u8>) {
    let r = width / 2;
    let (x, y) = (p.0.round() as i64, p.1.round() as i64);
    for dy in -r..=r {
        for dx in -r..=r {
            let (px, py) = (x + dx, y + dy);
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
}
