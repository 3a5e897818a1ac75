"""The only package that touches pycolmap's model layer: COLMAP models, rig configs, CSVs."""
