"""Image-side tools with OpenCV: exact undistortion, coded-target marks, residual thumbnails."""
