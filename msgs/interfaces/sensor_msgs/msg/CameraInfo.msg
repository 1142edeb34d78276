# This message defines meta information for a camera. It should be in a
# camera namespace on topic "camera_info" and accompanied by up to five
# image topics named:
#
#   image_raw - raw data from the camera driver, possibly Bayer encoded

std_msgs/Header header # Header timestamp should be acquisition time of image

uint32 height
uint32 width

# The distortion model used. Supported models are listed in
# sensor_msgs/distortion_models.hpp.
string distortion_model

# The distortion parameters, size depending on the distortion model.
float64[] d

# Intrinsic camera matrix for the raw (distorted) images (row-major 3x3).
float64[9]  k

# Rectification matrix (stereo cameras only), row-major 3x3.
float64[9]  r

# Projection/camera matrix, row-major 3x4.
float64[12] p

# Operational parameters
uint32 binning_x
uint32 binning_y

# Region of interest (subwindow of full camera resolution)
RegionOfInterest roi
