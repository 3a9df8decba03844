"""groundmap.odometry"""
