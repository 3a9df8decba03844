"""groundmap.report"""
