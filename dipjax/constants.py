"""Physical and geometric constants shared by every module (lengths in sphere radii a).

The lowest module of the package: it imports nothing from dipjax, so any module may import it.
"""
import math

#: Contact distance: centres of touching spheres are one diameter, 2a, apart.
CONTACT = 2.0
#: Random close packing of equal spheres.
PHI_RCP = 0.64
#: Volume of one sphere of radius a = 1.
SPHERE_VOLUME = 4.0 / 3.0 * math.pi
#: Short-range pair physics (the exact two-sphere near field) acts below this separation (paper eq. 2).
NEAR_FIELD_CUTOFF = 4.0
