"""groundmap.estimation"""
