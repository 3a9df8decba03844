"""groundmap.eval"""
