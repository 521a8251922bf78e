//! Resizing. Images use antialiased convolution kernels (fast_image_resize, [`dense`]). Sparse
//! depth is never interpolated: each target pixel takes one real measurement or stays invalid
//! ([`sparse`]). Both can read a window of the source in place ([`CropBox`]), which is how the
//! augmentation's crop-rescale resizes without copying the crop first.

mod dense;
mod sparse;
#[cfg(target_arch = "x86_64")]
mod sparse_x86;

pub use dense::{resize_rgb8, resize_rgb8_window};
pub use sparse::{resize_sparse, resize_sparse_into};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFilter {
    /// Antialiased bilinear (triangle kernel scaled to the footprint), as PIL's BILINEAR.
    Bilinear,
    /// Box filter: the area average, as OpenCV's INTER_AREA when downscaling.
    Area,
}

impl ImageFilter {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "bilinear" => Some(Self::Bilinear),
            "area" => Some(Self::Area),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SparseResize {
    /// The valid source pixel whose centre is nearest the target centre, within the footprint.
    Nearest,
    /// The closest (smallest) valid depth within the footprint.
    MinPool,
}

impl SparseResize {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "nearest" => Some(Self::Nearest),
            "min" | "min-pool" | "closest" => Some(Self::MinPool),
            _ => None,
        }
    }
}

/// An integer box in frame pixels: top-left corner and size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropBox {
    pub top: usize,
    pub left: usize,
    pub height: usize,
    pub width: usize,
}

impl CropBox {
    /// The whole `height`×`width` frame.
    pub fn full(height: usize, width: usize) -> Self {
        Self {
            top: 0,
            left: 0,
            height,
            width,
        }
    }

    /// Whether the box is non-empty and lies inside a `height`×`width` frame.
    pub fn fits(&self, height: usize, width: usize) -> bool {
        let inside = |start: usize, len: usize, size: usize| {
            len > 0 && start.checked_add(len).is_some_and(|e| e <= size)
        };
        inside(self.top, self.height, height) && inside(self.left, self.width, width)
    }
}
