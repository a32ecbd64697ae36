"""3D left-ventricle tracking through a synthetic image sequence (paper Fig. 4): see README.md."""
