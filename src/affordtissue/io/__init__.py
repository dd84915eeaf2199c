"""Files and video: atomic writes, OpenCV decoding, heap release."""
