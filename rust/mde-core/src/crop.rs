//! Crop boxes used by KITTI depth work, as (top, bottom, left, right) half-open pixel ranges.
//! Fractions are those of Garg et al. and Eigen et al., truncated with `int()` like the
//! reference evaluations; the KB crop is the 352×1216 bottom-centre box of the benchmark.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropBox {
    pub top: usize,
    pub bottom: usize,
    pub left: usize,
    pub right: usize,
}

impl CropBox {
    pub fn height(&self) -> usize {
        self.bottom - self.top
    }
    pub fn width(&self) -> usize {
        self.right - self.left
    }
}

pub fn garg(h: usize, w: usize) -> CropBox {
    CropBox {
        top: (0.40810811 * h as f64) as usize,
        bottom: (0.99189189 * h as f64) as usize,
        left: (0.03594771 * w as f64) as usize,
        right: (0.96405229 * w as f64) as usize,
    }
}

pub fn eigen(h: usize, w: usize) -> CropBox {
    CropBox {
        top: (0.3324324 * h as f64) as usize,
        bottom: (0.91351351 * h as f64) as usize,
        ..garg(h, w)
    }
}

/// KB crop: 352×1216 from the bottom, centred horizontally. `None` if the frame is smaller.
pub fn kb(h: usize, w: usize) -> Option<CropBox> {
    if h < 352 || w < 1216 {
        return None;
    }
    let top = h - 352;
    let left = (w - 1216) / 2;
    Some(CropBox {
        top,
        bottom: top + 352,
        left,
        right: left + 1216,
    })
}

/// Copy a crop of a row-major H×W×C buffer.
pub fn crop<T: Copy>(src: &[T], w: usize, channels: usize, b: CropBox) -> Vec<T> {
    let mut out = Vec::with_capacity(b.height() * b.width() * channels);
    for r in b.top..b.bottom {
        let s = (r * w + b.left) * channels;
        out.extend_from_slice(&src[s..s + b.width() * channels]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_date_boxes_match_spec() {
        // (H, W, garg rows, garg cols, eigen rows, kb top/left) from SPEC §2.5.
        let table = [
            (375, 1242, (153, 371), (44, 1197), (124, 342), (23, 13)),
            (370, 1224, (151, 366), (43, 1180), (122, 337), (18, 4)),
            (374, 1238, (152, 370), (44, 1193), (124, 341), (22, 11)),
            (370, 1226, (151, 366), (44, 1181), (122, 337), (18, 5)),
            (376, 1241, (153, 372), (44, 1196), (124, 343), (24, 12)),
        ];
        for (h, w, gr, gc, er, kbtl) in table {
            let g = garg(h, w);
            assert_eq!((g.top, g.bottom), gr, "{h}x{w}");
            assert_eq!((g.left, g.right), gc, "{h}x{w}");
            let e = eigen(h, w);
            assert_eq!((e.top, e.bottom), er, "{h}x{w}");
            let k = kb(h, w).unwrap();
            assert_eq!((k.top, k.left), kbtl, "{h}x{w}");
        }
    }

    #[test]
    fn crop_copies_rows() {
        let src: Vec<u8> = (0..24).collect(); // 4x3x2
        let b = CropBox {
            top: 1,
            bottom: 3,
            left: 1,
            right: 3,
        };
        assert_eq!(crop(&src, 3, 2, b), vec![8, 9, 10, 11, 14, 15, 16, 17]);
    }
}
