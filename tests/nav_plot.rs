//! The episode PNG: its title names the episode, TC and SPD, its legend shows the marks, and
//! its scale bar is a round number of metres, checked against the great-circle distance
//! between the start and the target as drawn.
use navagent_gpu::nav::glyphs::{draw_text, fill_rect};
use navagent_gpu::nav::plot::{
    episode_title, plot_episode, AGENT, GOLD, INK, SIZE_PX, START, TARGET, TEXT_SCALE,
};
use navagent_gpu::nav::sample::map2seq_sample;

/// Centroid of the pixels of exactly colour `c` below row `below` (under the legend).
fn centroid(img: &image::RgbImage, c: image::Rgb<u8>, below: u32) -> (f64, f64) {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
    for (x, y, p) in img.enumerate_pixels() {
        if *p == c && y > below {
            (sx, sy, n) = (sx + x as f64, sy + y as f64, n + 1.0);
        }
    }
    assert!(n > 0.0, "no pixel of {c:?}");
    (sx / n, sy / n)
}

fn haversine_m(a: (f64, f64), b: (f64, f64)) -> f64 {
    let (la1, lo1, la2, lo2) = (
        a.0.to_radians(),
        a.1.to_radians(),
        b.0.to_radians(),
        b.1.to_radians(),
    );
    let h = ((la2 - la1) / 2.0).sin().powi(2)
        + la1.cos() * la2.cos() * ((lo2 - lo1) / 2.0).sin().powi(2);
    2.0 * 6_371_000.0 * h.sqrt().asin()
}

#[test]
fn the_plot_has_a_title_a_legend_and_a_scale_bar_in_metres() {
    let ds = map2seq_sample();
    let inst = &ds.instances[0];
    let agent = &inst.route[..3];
    let title = episode_title(&inst.id, 0, 37);
    assert_eq!(title, format!("episode {}  TC 0  SPD 37", inst.id));
    let dir = std::env::temp_dir().join(format!("nav_plot_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let png = dir.join("episode.png");
    plot_episode(&ds.graph, &inst.route, agent, &title, &png).unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(img.dimensions(), (SIZE_PX, SIZE_PX));

    // The title band is exactly the title's text on white.
    let band = 7 * TEXT_SCALE + 16;
    let mut want = image::RgbImage::from_pixel(SIZE_PX, band, image::Rgb([255, 255, 255]));
    fill_rect(&mut want, 0, 0, SIZE_PX, band, image::Rgb([255, 255, 255]));
    draw_text(&mut want, 10, 8, &title, TEXT_SCALE, INK);
    for y in 0..band {
        for x in 0..SIZE_PX {
            assert_eq!(
                img.get_pixel(x, y),
                want.get_pixel(x, y),
                "title pixel ({x}, {y})"
            );
        }
    }
    // The legend (top left, under the title) holds a swatch of every mark's colour.
    let legend =
        |c: image::Rgb<u8>| (band..band + 140).any(|y| (10..50).any(|x| *img.get_pixel(x, y) == c));
    for c in [GOLD, AGENT, START, TARGET] {
        assert!(legend(c), "legend swatch {c:?}");
    }

    // Metres per pixel from the start and target marks and their great-circle distance.
    let (s, t) = (centroid(&img, START, 180), centroid(&img, TARGET, 180));
    let px = ((s.0 - t.0).powi(2) + (s.1 - t.1).powi(2)).sqrt();
    let ll = |v: u32| (ds.graph.panorama(v).lat, ds.graph.panorama(v).lng);
    let metres = haversine_m(ll(inst.route[0]), ll(*inst.route.last().unwrap()));
    let m_per_px = metres / px;
    // The scale bar: the longest run of ink on one row of the bottom-right corner.
    let mut bar_px = 0u32;
    for y in SIZE_PX - 60..SIZE_PX {
        let mut run = 0;
        for x in SIZE_PX / 2..SIZE_PX {
            run = if *img.get_pixel(x, y) == INK {
                run + 1
            } else {
                0
            };
            bar_px = bar_px.max(run);
        }
    }
    let bar_m = bar_px as f64 * m_per_px;
    let decade = 10f64.powf(bar_m.log10().floor());
    let nearest_round = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|k| k * decade)
        .min_by(|a, b| (a - bar_m).abs().total_cmp(&(b - bar_m).abs()))
        .unwrap();
    assert!(
        (bar_m / nearest_round - 1.0).abs() < 0.02,
        "the bar is {bar_px} px = {bar_m:.1} m, not a round length ({m_per_px:.3} m/px)"
    );
    // About a fifth of the width, as the plot chooses it.
    assert!(
        (SIZE_PX / 12..=SIZE_PX / 4).contains(&bar_px),
        "{bar_px} px"
    );
}
