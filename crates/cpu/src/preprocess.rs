//! Reference preprocessing (§4) in f64, one frame at a time.

use thermalloc_core::frame::Frame;
use thermalloc_core::model::config::{Config, RawRange};
use thermalloc_core::model::preprocess::gaussian_taps;

/// OpenCV's BORDER_REFLECT_101: −1 reads 1, n reads n−2.
pub fn reflect101(mut i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    while i < 0 || i >= n {
        if i < 0 {
            i = -i;
        }
        if i >= n {
            i = 2 * n - 2 - i;
        }
    }
    i as usize
}

/// Steps 1–3: the sharpened frame T' on the 8-bit scale, at the frame's own size.
pub fn sharpened(frame: &Frame, c: &Config) -> Vec<f64> {
    let raw: Vec<f64> = frame.values_f32().map(|v| v as f64).collect();
    let scaled: Vec<f64> = if frame.is_sixteen_bit() {
        let (lo, hi) = match c.raw_range {
            RawRange::MinMax => (
                raw.iter().cloned().fold(f64::INFINITY, f64::min),
                raw.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            ),
            RawRange::Fixed { lo, hi } => (lo as f64, hi as f64),
        };
        raw.iter()
            .map(|&v| {
                if hi == lo {
                    0.0
                } else {
                    (255.0 * (v - lo) / (hi - lo)).clamp(0.0, 255.0)
                }
            })
            .collect()
    } else {
        raw
    };
    let p: Vec<f64> = scaled
        .iter()
        .map(|&v| (c.contrast as f64 * v + c.brightness as f64).clamp(0.0, 255.0))
        .collect();
    if c.sharpen == 0.0 {
        return p;
    }
    let (w, h) = (frame.width, frame.height);
    let taps = gaussian_taps(c.sigma);
    let r = (taps.len() / 2) as isize;
    let mut rows = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            rows[y * w + x] = taps
                .iter()
                .enumerate()
                .map(|(t, wt)| wt * p[y * w + reflect101(x as isize + t as isize - r, w)])
                .sum();
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let g: f64 = taps
                .iter()
                .enumerate()
                .map(|(t, wt)| wt * rows[reflect101(y as isize + t as isize - r, h) * w + x])
                .sum();
            let v = p[y * w + x];
            out[y * w + x] = (v + c.sharpen as f64 * (v - g)).clamp(0.0, 255.0);
        }
    }
    out
}

/// `interpolate(mode="bilinear", align_corners=False)` of one plane, no antialiasing.
pub fn resize_bilinear(src: &[f64], w: usize, h: usize, ow: usize, oh: usize) -> Vec<f64> {
    let coord = |d: usize, inp: usize, out: usize| {
        let s = ((d as f64 + 0.5) * inp as f64 / out as f64 - 0.5).clamp(0.0, (inp - 1) as f64);
        let i0 = s.floor() as usize;
        (i0, (i0 + 1).min(inp - 1), s - i0 as f64)
    };
    let mut out = Vec::with_capacity(ow * oh);
    for y in 0..oh {
        let (y0, y1, fy) = coord(y, h, oh);
        for x in 0..ow {
            let (x0, x1, fx) = coord(x, w, ow);
            let top = src[y0 * w + x0] * (1.0 - fx) + src[y0 * w + x1] * fx;
            let bottom = src[y1 * w + x0] * (1.0 - fx) + src[y1 * w + x1] * fx;
            out.push(top * (1.0 - fy) + bottom * fy);
        }
    }
    out
}

/// All of §4: the network input [3, input_height, input_width] of one frame, NCHW.
pub fn preprocess(frame: &Frame, c: &Config) -> Vec<f64> {
    let t = sharpened(frame, c);
    let (oh, ow) = (c.input_height, c.input_width);
    let plane = if (frame.width, frame.height) == (ow, oh) {
        t
    } else {
        resize_bilinear(&t, frame.width, frame.height, ow, oh)
    };
    let mut out = Vec::with_capacity(3 * plane.len());
    for ch in 0..3 {
        let (mean, std) = (c.pixel_mean[ch] as f64, c.pixel_std[ch] as f64);
        out.extend(plane.iter().map(|v| (v / 255.0 - mean) / std));
    }
    out
}
