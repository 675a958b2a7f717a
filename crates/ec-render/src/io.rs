//! Images people look at: PNG files, image grids and animated GIF rollouts.
//!
//! Images come out of the renderer channel-planar (`[3, R, R]`, the original's layout); these
//! helpers turn them into `image::RgbImage`s, lay them out in grids with labels, and write PNG
//! and GIF files atomically (temp file + rename).

use ec_data::atomic::write_atomic;
use image::{Rgb, RgbImage};
use std::path::Path;

/// Errors of image output; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{path}: {msg}")]
    Write { path: String, msg: String },
    #[error("invalid image data: {0}")]
    Invalid(String),
}

/// A `[3, R, R]` channel-planar u8 image as an RGB image.
pub fn planar_to_image(chw: &[u8], resolution: u32) -> Result<RgbImage, ImageError> {
    let r = resolution as usize;
    if chw.len() != 3 * r * r {
        return Err(ImageError::Invalid(format!(
            "expected 3×{r}×{r} = {} bytes, got {}",
            3 * r * r,
            chw.len()
        )));
    }
    Ok(RgbImage::from_fn(resolution, resolution, |x, y| {
        let i = y as usize * r + x as usize;
        Rgb([chw[i], chw[r * r + i], chw[2 * r * r + i]])
    }))
}

/// Splits `[N, 3, R, R]` planar images (any number of leading images) into RGB images.
pub fn planar_batch_to_images(data: &[u8], resolution: u32) -> Result<Vec<RgbImage>, ImageError> {
    let per = 3 * (resolution as usize).pow(2);
    if per == 0 || !data.len().is_multiple_of(per) {
        return Err(ImageError::Invalid(format!(
            "{} bytes is not a whole number of 3×{resolution}×{resolution} images",
            data.len()
        )));
    }
    data.chunks(per).map(|c| planar_to_image(c, resolution)).collect()
}

/// Encodes `img` as PNG and writes it atomically.
pub fn save_png(path: &Path, img: &RgbImage) -> Result<(), ImageError> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| ImageError::Write { path: path.display().to_string(), msg: e.to_string() })?;
    write_atomic(path, &bytes)
        .map_err(|e| ImageError::Write { path: path.display().to_string(), msg: e.to_string() })
}

/// Lays `cells` out row by row, `cols` per row, `pad` pixels apart on a dark background. Cells
/// may differ in size; each grid cell takes the largest size.
pub fn grid(cells: &[RgbImage], cols: usize, pad: u32) -> RgbImage {
    let cols = cols.max(1);
    let rows = cells.len().div_ceil(cols).max(1);
    let cw = cells.iter().map(|c| c.width()).max().unwrap_or(1);
    let ch = cells.iter().map(|c| c.height()).max().unwrap_or(1);
    let w = cols as u32 * cw + (cols as u32 + 1) * pad;
    let h = rows as u32 * ch + (rows as u32 + 1) * pad;
    let mut out = RgbImage::from_pixel(w, h, Rgb([24, 24, 24]));
    for (k, c) in cells.iter().enumerate() {
        let x0 = pad + (k % cols) as u32 * (cw + pad);
        let y0 = pad + (k / cols) as u32 * (ch + pad);
        image::imageops::replace(&mut out, c, x0 as i64, y0 as i64);
    }
    out
}

/// Scales an image up by an integer factor (nearest neighbour), for small renders.
pub fn upscale(img: &RgbImage, factor: u32) -> RgbImage {
    let f = factor.max(1);
    RgbImage::from_fn(img.width() * f, img.height() * f, |x, y| *img.get_pixel(x / f, y / f))
}

/// A 3×5 pixel font for labels: digits, a few letters and punctuation.
fn glyph(c: char) -> Option<[u8; 5]> {
    // Each row is 3 bits, most significant = left.
    Some(match c.to_ascii_lowercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        't' => [7, 2, 2, 2, 2],
        'g' => [7, 4, 5, 5, 7],
        'o' => [7, 5, 5, 5, 7],
        'a' => [7, 5, 7, 5, 5],
        'l' => [4, 4, 4, 4, 7],
        's' => [7, 4, 7, 1, 7],
        'e' => [7, 4, 7, 4, 7],
        'p' => [7, 5, 7, 4, 4],
        'r' => [7, 5, 6, 5, 5],
        'i' => [7, 2, 2, 2, 7],
        'm' => [5, 7, 7, 5, 5],
        'n' => [7, 5, 5, 5, 5],
        'd' => [6, 5, 5, 5, 6],
        'f' => [7, 4, 7, 4, 4],
        'c' => [7, 4, 4, 4, 7],
        'u' => [5, 5, 5, 5, 7],
        'v' => [5, 5, 5, 5, 2],
        'w' => [5, 5, 7, 7, 5],
        '=' => [0, 7, 0, 7, 0],
        ':' => [0, 2, 0, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '-' => [0, 0, 7, 0, 0],
        '_' => [0, 0, 0, 0, 7],
        'b' => [6, 5, 6, 5, 6],
        'h' => [5, 5, 7, 5, 5],
        'k' => [5, 5, 6, 5, 5],
        'x' => [5, 5, 2, 5, 5],
        'y' => [5, 5, 2, 2, 2],
        '.' => [0, 0, 0, 0, 2],
        ' ' => [0, 0, 0, 0, 0],
        _ => return None,
    })
}

/// Draws `text` with its top-left corner at (x, y), each font pixel `scale`² image pixels, on a
/// dark box so it stays readable over any image. Unknown characters are skipped.
pub fn draw_label(img: &mut RgbImage, x: u32, y: u32, text: &str, scale: u32) {
    let s = scale.max(1);
    let glyphs: Vec<[u8; 5]> = text.chars().filter_map(glyph).collect();
    let w = (glyphs.len() as u32 * 4 + 1) * s;
    let h = 7 * s;
    for py in y..(y + h).min(img.height()) {
        for px in x..(x + w).min(img.width()) {
            img.put_pixel(px, py, Rgb([0, 0, 0]));
        }
    }
    for (k, g) in glyphs.iter().enumerate() {
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits >> (2 - col) & 1 == 1 {
                    for dy in 0..s {
                        for dx in 0..s {
                            let px = x + (1 + k as u32 * 4 + col) * s + dx;
                            let py = y + (1 + row as u32) * s + dy;
                            if px < img.width() && py < img.height() {
                                img.put_pixel(px, py, Rgb([255, 255, 255]));
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Writes an animated GIF (looping, `delay_ms` per frame) atomically.
pub fn save_gif(path: &Path, frames: &[RgbImage], delay_ms: u32) -> Result<(), ImageError> {
    let err = |msg: String| ImageError::Write { path: path.display().to_string(), msg };
    let mut bytes = Vec::new();
    {
        let mut enc = image::codecs::gif::GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(image::codecs::gif::Repeat::Infinite).map_err(|e| err(e.to_string()))?;
        for f in frames {
            let rgba = image::DynamicImage::ImageRgb8(f.clone()).into_rgba8();
            let frame = image::Frame::from_parts(
                rgba,
                0,
                0,
                image::Delay::from_numer_denom_ms(delay_ms, 1),
            );
            enc.encode_frame(frame).map_err(|e| err(e.to_string()))?;
        }
    }
    write_atomic(path, &bytes).map_err(|e| err(e.to_string()))
}

/// One frame of a rollout GIF: the views of the current observation, then the goal's views,
/// with a step counter.
pub fn rollout_frame(views: &[RgbImage], goal: &[RgbImage], step: usize, scale: u32) -> RgbImage {
    let mut cells: Vec<RgbImage> = views.iter().map(|v| upscale(v, scale)).collect();
    cells.extend(goal.iter().map(|g| {
        let mut g = upscale(g, scale);
        draw_label(&mut g, 2, 2, "goal", 2);
        g
    }));
    let mut out = grid(&cells, cells.len(), 4);
    draw_label(&mut out, 6, 6, &format!("t={step}"), 2);
    out
}

/// A line chart of one or more series `(label, points)` on a log-scale y axis when
/// `log_y` (losses), with the y range printed at the left edge and the x range below; colours
/// cycle through a fixed palette. Good enough to see a learning curve without another crate.
pub fn line_chart(
    series: &[(&str, Vec<(f64, f64)>)],
    width: u32,
    height: u32,
    log_y: bool,
) -> RgbImage {
    let (w, h) = (width.max(64), height.max(48));
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let colors = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189]];
    let ty = |y: f64| if log_y { y.max(1e-12).log10() } else { y };
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|(_, p)| p.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite() && (!log_y || *y > 0.0))
        .collect();
    let (left, right, top, bottom) = (40u32, 8u32, 8u32, 24u32);
    let (pw, ph) = ((w - left - right) as f64, (h - top - bottom) as f64);
    // Axes.
    for x in left..w - right {
        img.put_pixel(x, h - bottom, Rgb([0, 0, 0]));
    }
    for y in top..=h - bottom {
        img.put_pixel(left, y, Rgb([0, 0, 0]));
    }
    if pts.is_empty() {
        return img;
    }
    let (x0, x1) =
        pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = pts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(ty(p.1)), b.max(ty(p.1))));
    let (xs, ys) = ((x1 - x0).max(1e-12), (y1 - y0).max(1e-12));
    let to_px = |x: f64, y: f64| {
        (left as f64 + (x - x0) / xs * pw, top as f64 + (1.0 - (ty(y) - y0) / ys) * ph)
    };
    for (k, (_, p)) in series.iter().enumerate() {
        let c = Rgb(colors[k % colors.len()]);
        let mut prev: Option<(f64, f64)> = None;
        for &(x, y) in
            p.iter().filter(|(x, y)| x.is_finite() && y.is_finite() && (!log_y || *y > 0.0))
        {
            let q = to_px(x, y);
            if let Some(a) = prev {
                let n = ((q.0 - a.0).abs().max((q.1 - a.1).abs()).ceil() as usize).max(1);
                for i in 0..=n {
                    let f = i as f64 / n as f64;
                    let (px, py) = (a.0 + (q.0 - a.0) * f, a.1 + (q.1 - a.1) * f);
                    if px >= 0.0 && py >= 0.0 && (px as u32) < w && (py as u32) < h {
                        img.put_pixel(px as u32, py as u32, c);
                    }
                }
            }
            prev = Some(q);
        }
    }
    // Legend: a colour swatch and the series name, top right.
    for (k, (name, _)) in series.iter().enumerate() {
        let y = top + 2 + 10 * k as u32;
        let x = w.saturating_sub(right + 90);
        for dx in 0..10 {
            for dy in 0..3 {
                img.put_pixel(x + dx, y + 3 + dy, Rgb(colors[k % colors.len()]));
            }
        }
        draw_label(&mut img, x + 14, y, name, 1);
    }
    let fmt = |v: f64| if log_y { format!("{:.3}", 10f64.powf(v)) } else { format!("{v:.3}") };
    draw_label(&mut img, 0, top, &fmt(y1), 1);
    draw_label(&mut img, 0, h - bottom - 8, &fmt(y0), 1);
    draw_label(&mut img, left, h - bottom + 4, &format!("{x0:.0}"), 1);
    draw_label(&mut img, w.saturating_sub(right + 40), h - bottom + 4, &format!("{x1:.0}"), 1);
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planar_conversion_keeps_channels_apart() {
        // 2×2 image: R plane 10.., G plane 20.., B plane 30..
        let chw: Vec<u8> = vec![10, 11, 12, 13, 20, 21, 22, 23, 30, 31, 32, 33];
        let img = planar_to_image(&chw, 2).expect("valid");
        assert_eq!(img.get_pixel(1, 0).0, [11, 21, 31]);
        assert_eq!(img.get_pixel(0, 1).0, [12, 22, 32]);
        assert!(planar_to_image(&chw[..11], 2).is_err());
        assert_eq!(planar_batch_to_images(&[chw.clone(), chw].concat(), 2).expect("two").len(), 2);
    }

    #[test]
    fn grid_places_cells_row_by_row() {
        let a = RgbImage::from_pixel(4, 4, Rgb([255, 0, 0]));
        let b = RgbImage::from_pixel(4, 4, Rgb([0, 255, 0]));
        let g = grid(&[a.clone(), b, a], 2, 1);
        assert_eq!(g.dimensions(), (2 * 4 + 3, 2 * 4 + 3));
        assert_eq!(g.get_pixel(1, 1).0, [255, 0, 0]);
        assert_eq!(g.get_pixel(6, 1).0, [0, 255, 0]);
        assert_eq!(g.get_pixel(1, 6).0, [255, 0, 0]);
        assert_eq!(g.get_pixel(6, 6).0, [24, 24, 24]);
    }

    #[test]
    fn png_and_gif_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut img = RgbImage::from_pixel(16, 16, Rgb([0, 0, 200]));
        draw_label(&mut img, 0, 0, "t=3", 1);
        let p = dir.path().join("a.png");
        save_png(&p, &img).expect("png");
        let back = image::open(&p).expect("decode").into_rgb8();
        assert_eq!(back, img);
        let frames = vec![img.clone(), upscale(&img, 1)];
        let g = dir.path().join("a.gif");
        save_gif(&g, &frames, 100).expect("gif");
        let dec = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(
            std::fs::File::open(&g).expect("open"),
        ))
        .expect("gif decoder");
        use image::AnimationDecoder;
        assert_eq!(dec.into_frames().count(), 2);
    }

    #[test]
    fn line_chart_draws_a_falling_curve_from_top_left_to_bottom_right() {
        let pts: Vec<(f64, f64)> = (1..=100).map(|i| (i as f64, 1.0 / i as f64)).collect();
        let img = line_chart(&[("loss", pts)], 200, 120, true);
        let blue = |x: u32, y: u32| img.get_pixel(x, y).0 == [31, 119, 180];
        let col_has_blue = |x: u32| (0..120).filter(|&y| blue(x, y)).min();
        let start = col_has_blue(41).expect("curve at the left");
        let end = col_has_blue(190).expect("curve at the right");
        assert!(start < 20 && end > 90, "start row {start}, end row {end}");
    }

    #[test]
    fn labels_draw_white_on_black() {
        let mut img = RgbImage::from_pixel(40, 10, Rgb([100, 100, 100]));
        draw_label(&mut img, 0, 0, "1", 1);
        // '1' row 0 is 010: the middle column of the first glyph is lit.
        assert_eq!(img.get_pixel(2, 1).0, [255, 255, 255]);
        assert_eq!(img.get_pixel(1, 1).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(30, 5).0, [100, 100, 100]);
    }
}
