"""groundmap.fusion"""
