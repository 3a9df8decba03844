"""groundmap.calib"""
