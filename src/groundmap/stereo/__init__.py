"""groundmap.stereo"""
