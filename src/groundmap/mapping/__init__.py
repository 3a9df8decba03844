"""groundmap.mapping"""
