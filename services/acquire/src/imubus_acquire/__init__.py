"""imubus acquire service: reads an IMU (or a simulator) and publishes raw samples"""
