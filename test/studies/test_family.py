"""
Tests of kc_ros.studies.family (generated trials with exact truth) and of the 'auto' values
on a few of its members.

Oracles: the model's constraint equations at the three levels (the truth must satisfy them
to round-off), the corruption level drawn for a member, and the paper's KCP-Newmark(3.5, 40)
run on the same trial (the targets of `kc_ros.studies.family.TARGETS`).
"""

import numpy as np
import pytest

from kc_ros.core.autotune import constraint_noise
from kc_ros.studies.family import evaluate, family, FourBarGeometry, meets, METHODS, ratios

SHORT = (2.0, 3.0)


@pytest.fixture(scope='module')
def members():
    return family(6, 3, SHORT)


def test_family_is_seeded_and_covers_the_kinds_and_noises(members):
    again = family(6, 3, SHORT)
    assert [m.label for m in members] == [m.label for m in again]
    assert {m.kind for m in members} == {'fourbar', 'openchain'}
    assert {m.noise for m in members} == {'gaussian', 'sinusoidal', 'wobble'}
    assert [m.label for m in family(6, 4, SHORT)] != [m.label for m in members]


@pytest.mark.parametrize('index', range(6))
def test_truth_satisfies_the_constraints_at_three_levels(members, index):
    trial = members[index].trial()
    c = trial.model.constraints
    scale = trial.model.length_scale
    speed = np.max(np.abs(trial.qd[:, :-trial.model.n_angles])) / scale
    for q, qd, qdd in zip(trial.q, trial.qd, trial.qdd):
        jac = c.jacobian(q)
        assert np.max(np.abs(c.phi(q))) < 1e-9 * scale ** 2
        assert np.max(np.abs(jac @ qd)) < 1e-9 * scale ** 2 * (1 + speed)
        assert np.max(np.abs(jac @ qdd + c.convective(q, qd))) < 1e-8 * scale ** 2 * \
            (1 + speed) ** 2


def test_fourbar_geometries_are_crank_rockers(members):
    for m in family(30, 5, SHORT, kinds=('fourbar',)):
        g = m.geometry
        links = sorted([g.ground_length, g.crank_length, g.coupler_length, g.rocker_length])
        assert g.crank_length == links[0]
        assert links[0] + links[3] < links[1] + links[2]
        assert 0.2 <= links[0] and links[3] <= 10.0
        assert isinstance(g, FourBarGeometry)


@pytest.mark.parametrize('noise', ['gaussian', 'sinusoidal'])
def test_constraint_noise_finds_the_corruption_level(noise):
    for m in family(4, 7, SHORT, noises=(noise,)):
        trial = m.trial()
        held = [(t, x, None, None) for t, x in zip(trial.t[:100], trial.markers[:100])]
        level = m.level * trial.reference_length
        assert constraint_noise(trial.model, held) == pytest.approx(level, rel=0.25)


# The first four members of family(6, 3): True where the target is met with margin
# (ratio <= 0.95 target), else the measured miss, kept as a strict xfail.
EXPECTED = {
    'kcp-auto': {0: True, 1: True, 2: True, 3: True},
    'ekf-auto': {
        0: 'fourbar gaussian 0.15 %: qdd 0.52x the paper (target 0.5x)',
        1: 'openchain gaussian 0.37 %: qd 0.59x, qdd 1.45x (the likelihood picks 8 Hz)',
        2: 'fourbar sinusoidal 0.10 %: q 1.0x, no margin under the 1.0x target',
        3: 'openchain sinusoidal 0.61 %: q 1.39x (the likelihood, blind to a coloured '
           'corruption, picks 8 Hz)'},
}


@pytest.mark.parametrize('index', range(4))
@pytest.mark.parametrize('name', ['kcp-auto', 'ekf-auto'])
def test_auto_meets_the_targets(members, name, index, request):
    outcome = EXPECTED[name][index]
    if outcome is not True:
        request.applymarker(pytest.mark.xfail(strict=True, reason=outcome))
    scores = evaluate(members[index], {k: METHODS[k] for k in ('paper', name)})
    ratio = ratios(scores)[name]
    assert meets(name, ratio, margin=0.95), f'{members[index].label}: ratios {ratio}'


@pytest.mark.parametrize('seed, label', [(0, '#20 '), (1, '#14 ')])
def test_coloured_members_that_the_cross_validation_misleads_keep_the_prior(seed, label):
    """
    Two coloured (sinusoidal) four-bars where the cross-validation picked its highest
    cut-off, 30 Hz, and had 2.2x / 1.6x the paper's velocity error (4.5x / 3.7x on the
    accelerations): the paper's pair predicts their markers within PRIOR_PREDICTS of the
    corruption's variance, so 'auto' keeps it, says so, and is the paper.
    """
    from kc_ros.core.autotune import PRIOR_PREDICTS
    member = [m for m in family(24, seed) if m.label.startswith(label)][0]
    assert member.noise == 'sinusoidal'
    scores = evaluate(member, {k: METHODS[k] for k in ('paper', 'kcp-auto')})
    tuned = scores['kcp-auto']['tuned']
    assert "the paper's Newmark pair" in tuned['fallback']
    variance = 2 * tuned['constraint_noise'] ** 2
    assert tuned['prior_prediction_error'] < PRIOR_PREDICTS * variance
    assert tuned['smoother.cutoff_hz'] == pytest.approx(2.5684, abs=1e-3)
    assert meets('kcp-auto', ratios(scores)['kcp-auto'], margin=0.95)
