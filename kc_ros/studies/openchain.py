"""
A planar open chain (a leg in the sagittal plane) with exact truth, and a side-by-side with biorbd.

The chain is a pelvis that translates and tilts in the x-y plane (x anterior, y up,
z lateral), a thigh hinged to it at the hip joint centre and a shank hinged to the thigh
at the knee joint centre: five joint coordinates, in this order,

* ``pelvis_tx``, ``pelvis_ty`` (metres): the pelvis origin;
* ``pelvis_tilt`` (radians): the pelvis angle about z (anterior tilt negative);
* ``hip`` (radians): thigh from pelvis about z, flexion positive;
* ``knee`` (radians): shank from thigh about z, flexion negative.

Every segment carries three markers at fixed local offsets. The same chain is
described twice: as a kc_ros model (`openchain_model_dict`: markers, the pelvis origin
and the joint centres as unmeasured points, one rigid body per segment, the three angles)
and as a biorbd ``.bioMod`` (`openchain_biomod`: ``translations xy rotations z`` on the
pelvis, ``rotations z`` at hip and knee). The truth (`openchain_truth`) gives the joint
coordinates and the markers with their exact derivatives.

`compare_with_biorbd` runs kc_ros pipelines and biorbd's extended Kalman filter on the
same noisy markers and scores both against the truth.

The chain and its truth are `kc_ros.studies.openchain_leg`, its two descriptions
`kc_ros.studies.openchain_models`, the side-by-side `kc_ros.studies.openchain_biorbd`;
their names are importable from here.
"""

from kc_ros.studies.openchain_biorbd import (BIORBD_NOISE_FACTORS, biorbd_model,
                                             BiorbdMissingError, compare_with_biorbd,
                                             PEER_COLUMNS, PeerRow, run_biorbd)
from kc_ros.studies.openchain_leg import (corrupt_markers, DOF_NAMES, FREQUENCY_RANGE,
                                          HIP_IN_PELVIS, KNEE_IN_THIGH, MARKER_NAMES, MOTION,
                                          OpenChainTruth, openchain_truth, POINT_NAMES,
                                          SEGMENT_MARKERS, SEGMENTS)
from kc_ros.studies.openchain_models import (KC_COORDINATES, kc_columns, openchain_biomod,
                                             openchain_model, openchain_model_dict,
                                             truth_coordinates)

__all__ = ['BIORBD_NOISE_FACTORS', 'BiorbdMissingError', 'DOF_NAMES', 'FREQUENCY_RANGE',
           'HIP_IN_PELVIS', 'KC_COORDINATES', 'KNEE_IN_THIGH', 'MARKER_NAMES', 'MOTION',
           'OpenChainTruth', 'PEER_COLUMNS', 'POINT_NAMES', 'PeerRow', 'SEGMENTS',
           'SEGMENT_MARKERS', 'biorbd_model', 'compare_with_biorbd', 'corrupt_markers',
           'kc_columns', 'openchain_biomod', 'openchain_model', 'openchain_model_dict',
           'openchain_truth', 'run_biorbd', 'truth_coordinates']
