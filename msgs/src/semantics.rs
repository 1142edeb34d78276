//! Checks on the meaning of fields, called by the generated `validate`.

use crate::validate::ValidationError;
use crate::RosMessage;
use crate::{builtin_interfaces::Time, sensor_msgs, visdyn_msgs};

/// Bytes per pixel of the `sensor_msgs/Image` encodings visdyn accepts
/// (the packed 8- and 16-bit encodings of `image_encodings.hpp`), or `None`
/// for an encoding it does not know.
pub fn image_bytes_per_pixel(encoding: &str) -> Option<u32> {
    Some(match encoding {
        "mono8" | "8UC1" | "bayer_rggb8" | "bayer_bggr8" | "bayer_gbrg8" | "bayer_grbg8" => 1,
        "mono16" | "16UC1" | "8UC2" => 2,
        "rgb8" | "bgr8" | "8UC3" => 3,
        "rgba8" | "bgra8" | "8UC4" | "32FC1" => 4,
        "rgb16" | "bgr16" | "16UC3" => 6,
        "rgba16" | "bgra16" | "16UC4" | "32FC2" => 8,
        "32FC3" => 12,
        "32FC4" => 16,
        _ => return None,
    })
}

pub(crate) fn check_time(t: &Time) -> Result<(), ValidationError> {
    if t.nanosec >= 1_000_000_000 {
        return Err(ValidationError::new(
            Time::TYPE_NAME,
            "nanosec",
            format!("{} is not below 1e9", t.nanosec),
        ));
    }
    Ok(())
}

pub(crate) fn check_image(img: &sensor_msgs::Image) -> Result<(), ValidationError> {
    let err = |field, reason| {
        Err(ValidationError::new(
            sensor_msgs::Image::TYPE_NAME,
            field,
            reason,
        ))
    };
    let Some(bpp) = image_bytes_per_pixel(&img.encoding) else {
        return err("encoding", format!("unknown encoding {:?}", img.encoding));
    };
    if img.is_bigendian > 1 {
        return err(
            "is_bigendian",
            format!("{} is not 0 or 1", img.is_bigendian),
        );
    }
    let min_step = u64::from(img.width) * u64::from(bpp);
    if u64::from(img.step) < min_step {
        return err(
            "step",
            format!(
                "{} is less than width {} x {} bytes per pixel ({})",
                img.step, img.width, bpp, img.encoding
            ),
        );
    }
    let expected = u64::from(img.height) * u64::from(img.step);
    if img.data.len() as u64 != expected {
        return err(
            "data",
            format!(
                "length {} disagrees with height {} x step {} = {}",
                img.data.len(),
                img.height,
                img.step,
                expected
            ),
        );
    }
    Ok(())
}

pub(crate) fn check_camera_info(info: &sensor_msgs::CameraInfo) -> Result<(), ValidationError> {
    let all = info.k.iter().chain(&info.r).chain(&info.p).chain(&info.d);
    if all.clone().any(|v| !v.is_finite()) {
        return Err(ValidationError::new(
            sensor_msgs::CameraInfo::TYPE_NAME,
            "k",
            "calibration holds a non-finite value".to_string(),
        ));
    }
    Ok(())
}

pub(crate) fn check_projectile_array(
    arr: &visdyn_msgs::ProjectileArray,
) -> Result<(), ValidationError> {
    if arr.projectiles.len() > arr.max_projectiles as usize {
        return Err(ValidationError::new(
            visdyn_msgs::ProjectileArray::TYPE_NAME,
            "projectiles",
            format!(
                "{} projectiles listed, more than max_projectiles {}",
                arr.projectiles.len(),
                arr.max_projectiles
            ),
        ));
    }
    Ok(())
}

pub(crate) fn check_dynamics_estimate(
    est: &visdyn_msgs::DynamicsEstimate,
) -> Result<(), ValidationError> {
    let ty = visdyn_msgs::DynamicsEstimate::TYPE_NAME;
    let expected = u64::from(est.token_count) * u64::from(est.token_dim);
    if est.tokens.len() as u64 != expected {
        return Err(ValidationError::new(
            ty,
            "tokens",
            format!(
                "length {} disagrees with token_count {} x token_dim {} = {}",
                est.tokens.len(),
                est.token_count,
                est.token_dim,
                expected
            ),
        ));
    }
    if est.token_presence.len() != est.token_count as usize {
        return Err(ValidationError::new(
            ty,
            "token_presence",
            format!(
                "length {} disagrees with token_count {}",
                est.token_presence.len(),
                est.token_count
            ),
        ));
    }
    let want = u64::from(est.token_count) * (1 + est.horizons_s.len() as u64) * 3;
    if !est.horizons_s.is_empty() && est.predicted_positions.len() as u64 != want {
        return Err(ValidationError::new(
            ty,
            "predicted_positions",
            format!(
                "length {} disagrees with token_count {} x (1 + {} horizons) x 3 = {want}",
                est.predicted_positions.len(),
                est.token_count,
                est.horizons_s.len()
            ),
        ));
    }
    if est.horizons_s.is_empty() && !est.predicted_positions.is_empty() {
        return Err(ValidationError::new(
            ty,
            "predicted_positions",
            format!(
                "{} values without horizons_s",
                est.predicted_positions.len()
            ),
        ));
    }
    if !est.horizons_s.windows(2).all(|w| w[0] < w[1])
        || !est.horizons_s.iter().all(|h| h.is_finite() && *h > 0.0)
    {
        return Err(ValidationError::new(
            ty,
            "horizons_s",
            format!("must be positive and increasing, got {:?}", est.horizons_s),
        ));
    }
    Ok(())
}
