"""The only package that touches pycolmap's model layer: COLMAP models, rig configs, CSVs.

Importing it checks pycolmap's version (and loads the system zlib before pycolmap, see
``colmap_rig._version_check``).
"""

from colmap_rig._version_check import check_pycolmap

PYCOLMAP_VERSION = check_pycolmap()
