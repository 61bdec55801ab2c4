"""``python -m pipeline.calibrate VIDEO``: propose the tank corners and write the sidecar.

A lab bringing its own video needs ``calibration.tank_corners_px``: the four tank
corners at the waterline, in raw pixels, in the contract's order (world (0,0), (L,0),
(L,W), (0,W): x along the long side, y to its left seen from above).  This tool:

1. takes the per-pixel median of frames spread over the video (the fish, glare and
   caustics average out, the tank stays);
2. undistorts with the camera model when given (``--camera``: then every tank edge is
   a straight line) and finds one long straight edge per image side (Hough lines);
3. samples a wide band across each side along the side's family of edge lines (they
   meet in one vanishing point) and takes the median along the side: a 1-D colour
   profile across the wall in which even a 2-grey-level waterline stands out;
4. fits a physical tank model to the four profiles at once: from the outside in, the
   rim's outer edge, the rim's inner edge (top of the wall), the waterline and the
   floor-to-wall line seen through the water, with the dry- and wet-wall heights in the
   same proportion to the distance from the nadir on every side and the same rim width
   (see the comment block "The tank model" below).  An edge invisible on one side is
   placed from the others;
5. follows the chosen waterlines out to the corners, intersects them, and checks the
   quadrilateral against the tank's aspect ratio (``--tank``) under the camera model;
6. orders the corners so x runs along the longer side and the turn (0,0)->(L,0)->(L,W)
   is counter-clockwise seen from above (in the image, whose v axis points down, that is
   clockwise); the first corner is the one at the image's bottom-left;
7. writes the sidecar (with the trial settings given on the command line) and an
   overlay PNG ``<stem>.corners.png`` to check the proposal by eye, and prints a
   confidence.  When another edge sequence fits almost as well, or the corners do not
   map to an L:W rectangle, or (without a camera model) the edges' bend near the corners
   is uncertain, or no tank is found at all, it writes no sidecar and asks, in one line,
   for the corners by hand (``--force`` writes the best guess anyway); the picture of
   what it found and why it refuses goes to ``<stem>.corners.rejected.png``.

``--roi X Y W H`` restricts the search to one rectangle of the frame (one arena of a
multi-arena setup); the corners are still written in the frame's pixels.
"""

from pipeline.calibrate.cli import main, overlay
from pipeline.calibrate.detect import (
    MIN_MARGIN,
    detect_corners,
    median_frame,
    order_corners,
    propose_corners,
)

__all__ = ["MIN_MARGIN", "detect_corners", "main", "median_frame", "order_corners", "overlay",
           "propose_corners"]  # fmt: skip
