"""imubus calibrate service: converts raw counts into SI units with a board profile"""
