"""Cameras, rigid transforms, the orientation conventions, and the projection engines (numba
z-buffer, Embree raycasting). Pure numpy/numba maths: nothing here reads a file.
"""
