"""groundmap.sim"""
