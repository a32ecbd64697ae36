"""Images and segmentation, independent of the backend: synthetic image sequences with noise at a
stated SNR (:mod:`.images`), gradient vector flow (:mod:`.gvf`), the GVF snake (:mod:`.snake`) and the
symmetric contour and region measures that score a segmentation (:mod:`.metrics`). Import the modules:
``from meshfree.imaging import gvf, images, metrics, snake``."""
