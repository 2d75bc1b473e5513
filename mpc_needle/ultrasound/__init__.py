"""3-D ultrasound: volumes with their probe pose and timing, their files, and needle detection in them."""
