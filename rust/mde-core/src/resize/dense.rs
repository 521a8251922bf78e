//! RGB8 resizing with fast_image_resize's convolution kernels.

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};

use super::{CropBox, ImageFilter};
use crate::error::{CoreError, Result};
use crate::image::Rgb8;

fn alg(filter: ImageFilter) -> ResizeAlg {
    match filter {
        ImageFilter::Bilinear => ResizeAlg::Convolution(FilterType::Bilinear),
        ImageFilter::Area => ResizeAlg::Convolution(FilterType::Box),
    }
}

pub fn resize_rgb8(img: &Rgb8, width: u32, height: u32, filter: ImageFilter) -> Result<Rgb8> {
    if width == 0 || height == 0 {
        return Err(CoreError::Invalid(format!(
            "target size {width}x{height} must be positive"
        )));
    }
    if (img.width, img.height) == (width, height) {
        return Ok(img.clone());
    }
    let src = Image::from_vec_u8(img.width, img.height, img.data.clone(), PixelType::U8x3)
        .map_err(|e| CoreError::Invalid(format!("resize source: {e}")))?;
    let mut dst = Image::new(width, height, PixelType::U8x3);
    Resizer::new()
        .resize(&src, &mut dst, &ResizeOptions::new().resize_alg(alg(filter)))
        .map_err(|e| CoreError::Invalid(format!("resize: {e}")))?;
    Ok(Rgb8 {
        width,
        height,
        data: dst.into_vec(),
    })
}

/// Resize the `window` of an interleaved RGB8 frame of `src_w`×`src_h` to `dst_w`×`dst_h`,
/// reading the window in place (the kernel's footprints are those of the window alone).
pub fn resize_rgb8_window(
    src: &[u8],
    src_w: usize,
    src_h: usize,
    window: CropBox,
    dst_w: usize,
    dst_h: usize,
    filter: ImageFilter,
) -> Result<Vec<u8>> {
    if dst_w == 0 || dst_h == 0 {
        return Err(CoreError::Invalid(format!(
            "target size {dst_w}x{dst_h} must be positive"
        )));
    }
    if !window.fits(src_h, src_w) {
        return Err(CoreError::Invalid(format!(
            "crop box {window:?} is not inside the {src_w}x{src_h} frame"
        )));
    }
    let img = ImageRef::new(src_w as u32, src_h as u32, src, PixelType::U8x3)
        .map_err(|e| CoreError::Invalid(format!("resize source: {e}")))?;
    let mut dst = Image::new(dst_w as u32, dst_h as u32, PixelType::U8x3);
    let opts = ResizeOptions::new().resize_alg(alg(filter)).crop(
        window.left as f64,
        window.top as f64,
        window.width as f64,
        window.height as f64,
    );
    Resizer::new()
        .resize(&img, &mut dst, &opts)
        .map_err(|e| CoreError::Invalid(format!("resize: {e}")))?;
    Ok(dst.into_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb_resize_shape_and_constant() {
        let img = Rgb8 {
            width: 10,
            height: 6,
            data: vec![77; 180],
        };
        for f in [ImageFilter::Bilinear, ImageFilter::Area] {
            let r = resize_rgb8(&img, 5, 3, f).unwrap();
            assert_eq!(r.data.len(), 45);
            assert!(r.data.iter().all(|&v| v == 77));
        }
    }
}
