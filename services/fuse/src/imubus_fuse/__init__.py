"""imubus fuse service: fuses calibrated samples into attitude"""
