"""Detection and identification of the LED calibration board in one camera image: one module per step
(:mod:`~carpaint.board.blobs`, :mod:`~carpaint.board.lattice`, :mod:`~carpaint.board.identity`), and
:mod:`~carpaint.board.detect`, which runs them and checks the result.

The board (:mod:`carpaint.rig_layout`) is an 11 x 11 grid of LEDs on an 8 mm pitch plus
one orientation marker LED one pitch beyond the (+5, +5) corner along +x. Geometric
calibration needs, for every camera and board pose, the sub-pixel image position of each
LED *and which LED it is*. :func:`detect_board` finds both from the image alone (no
camera model), for any in-plane rotation, perspective, missing LEDs and occlusion, and
raises :class:`BoardNotFound` with the reason rather than return ids it cannot vouch for.

1. **Blobs.** The mean of the colour channels less its background by reconstruction: a
   grey opening with a 5 px disc removes everything narrower than the disc (one LED, or a
   row of LEDs merged into a line by foreshortening), geodesic dilation under the image
   then restores the large structures it clipped, so the reflectance standards vanish
   corners and all (a plain opening leaves their corners as LED-like specks). Local
   maxima above a noise floor and a fraction of the typical LED peak are candidates;
   maxima on one flat (saturated) top are merged; large flat blobs are remnants of a
   standard. Centres are intensity-weighted centroids of the top-hat in a 5 x 5 window
   (3 x 3 among neighbours closer than 4 px).
2. **Lattice.** The blobs' mean lattice vectors come from the power spectrum of the
   top-hat image, which peaks on the reciprocal lattice (immune to the centroids' small
   errors, which in crowded views make neighbour distances alternate between whole
   pixels). Refitted at a seed near the middle, they start a labelling of blobs with
   integer lattice coordinates that grows ring by ring: a model of the patch labelled so
   far (affine while it is small, then a homography, exact for a plane) predicts the
   sites up to two steps beyond it, and a blob within 0.35 lattice steps along both local
   axes takes a site, so single missing LEDs are bridged. A homography over all labels
   then re-predicts every site. Blobs much dimmer or brighter than their lattice
   neighbours (LEDs cut by an occluder, slivers of a standard) are dropped.
3. **Grid axes.** The unimodular change of lattice basis that packs the blobs into the
   smallest axis-aligned box gives the board's axes (a diagonal can be the shortest
   lattice vector); the handedness comes from the homography, since the cameras always
   see the board's front.
4. **Identity.** A placement of the layout (one of four rotations and an offset) is
   consistent if every blob falls on an LED of it. Exactly one consistent placement must
   see the marker, and if others fit too (LEDs can be missing) the found LEDs must form
   a solid patch, else the marker may be a corner LED whose row is missing.
5. **Centres and checks.** Each LED's centroid is taken again in its Voronoi cell of the
   image lattice at the homography's prediction (a square window reaches into a close
   neighbour on one side and pulls the centroid towards it). LEDs far from the final
   homography are dropped. The result is refused if the board is seen nearly edge-on,
   if neighbouring LEDs are closer than 2 px (the sampling limit) or not separated by a
   dip in the light between them (aliased rows of LEDs can fake a coarser lattice), or
   if the homography is not that of a square grid seen through a pinhole camera.

Centres are in OpenCV pixel coordinates: the centre of pixel (column i, row j) is (i, j).

References
----------
Vincent 1993 (morphological reconstruction); Hartley & Zisserman 2004, section 4.4
(normalised DLT homography), section 8.8 (the image of the absolute conic constrains a
plane's homography); Cohen 1993, section 2.6.1 (Lagrange-Gauss lattice reduction).
"""

from __future__ import annotations

from carpaint.board.detect import detect_board
from carpaint.board.types import BoardDetection, BoardNotFound

__all__ = ["BoardDetection", "BoardNotFound", "detect_board"]
