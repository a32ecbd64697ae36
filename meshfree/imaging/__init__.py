"""Images and segmentation, independent of the backend: synthetic image sequences with noise at a
stated SNR (:mod:`.images`), gradient vector flow in 2D (:mod:`.gvf`) and on 3D volumes with anisotropic
voxels (:mod:`.volume`), the elastic-body snake in 2D and 3D (:mod:`.snake`) and the symmetric contour,
surface and region measures that score a segmentation (:mod:`.metrics`). Import the modules:
``from meshfree.imaging import gvf, images, metrics, snake, volume``."""
