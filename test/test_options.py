"""drisf_ros.options: one set of pipeline options for node, replay and evaluation, and the profiles."""

from __future__ import annotations

import pytest

from drisf_ros import options


def _replay_args(*flags: str):
    from drisf_ros.bag.replay import _parser

    return _parser().parse_args(['in.mcap', '--out', 'out', *flags])


def _eval_args(*flags: str):
    from drisf_ros.eval.cli import build_parser

    return build_parser().parse_args(['kitti', 'ROOT', '--out', 'OUT', *flags])


@pytest.mark.parametrize('value, ok', [(0.01, True), (1.0, True), (0.0, True), (-0.01, False), (1.5, False)])
def test_continuation_is_range_checked_alike_everywhere(value, ok):
    from drisf_ros.bag.replay import ReplayError, pipeline_config_from_args
    from drisf_ros.eval.cli import pipeline_config
    from drisf_ros.ros.params import _check_value

    for flag in ('--continuation', '--solver-continuation'):
        replay_args, eval_args = _replay_args(flag, str(value)), _eval_args(flag, str(value))
        if ok:
            expected = value or None  # 0 = off
            assert pipeline_config_from_args(replay_args).solver.gauss_newton.continuation == expected
            assert pipeline_config(eval_args).solver.gauss_newton.continuation == expected
            assert _check_value('solver.continuation', value) is None
        else:
            reason = f'solver.continuation must be in [0, 1]; got {value:g}'
            with pytest.raises(ReplayError) as replay_error:
                pipeline_config_from_args(replay_args)
            assert str(replay_error.value) == f'{reason} (command line: --solver-continuation)'
            with pytest.raises(SystemExit) as eval_error:
                pipeline_config(eval_args)
            assert str(eval_error.value) == f'drisf-eval: {reason} (command line: --solver-continuation)'
            assert _check_value('solver.continuation', value) == reason


def test_old_spellings_stay_as_aliases():
    for flags in (['--gn-iterations', '7'], ['--solver-iterations', '7'], ['--solver-max-iterations', '7']):
        assert options.given_values(_replay_args(*flags)) == {'solver.max_iterations': 7}
        assert options.given_values(_eval_args(*flags)) == {'solver.max_iterations': 7}
    assert options.given_values(_replay_args('--scale', '0.5')) == {'processing_scale': 0.5}
    assert options.given_values(_eval_args('--processing-scale', '0.5')) == {'processing_scale': 0.5}
    assert options.given_values(_replay_args('--prefer-accuracy')) == {'prefer_accuracy': True}
    assert options.given_values(_replay_args('--solver-extrapolate', 'false')) == {'solver.extrapolate': False}
    assert options.given_values(_replay_args()) == {}


def test_profiles_set_cues_and_budget_and_explicit_values_win():
    balanced = options.resolve({})
    assert balanced['profile'] == 'balanced' and balanced['stereo'] == 'auto' and balanced['solver.max_iterations'] == 20
    fast = options.resolve({'profile': 'fast'})
    assert fast['flow_preset'] == 'fast' and fast['solver.max_iterations'] == 20
    assert fast['solver.continuation'] == 0.01 and balanced['solver.continuation'] == 0.01
    assert options.pipeline_config(fast).solver.gauss_newton.continuation == 0.01
    assert options.pipeline_config(balanced).solver.gauss_newton.continuation == 0.01
    # The option's own default (and the accurate profile) is the paper's plain IRLS, 50 steps.
    accurate = options.resolve({'profile': 'accurate'})
    assert accurate['solver.continuation'] == 0.0 and accurate['solver.max_iterations'] == 50
    assert options.pipeline_config(accurate).solver.gauss_newton.continuation is None
    assert fast['solver.background_points'] < balanced['solver.background_points']
    assert options.resolve({'profile': 'fast', 'solver.max_iterations': 33})['solver.max_iterations'] == 33
    assert options.resolve({'profile': 'accurate'})['prefer_accuracy'] is True
    for values in (fast, balanced, options.resolve({'profile': 'accurate'})):
        assert values['processing_scale'] == 1.0  # every profile at full resolution
    config = options.pipeline_config(fast)
    assert config.flow_options == {'preset': 'fast'} and config.solver.background_points == 10_000
    # The proposals' RANSAC has the solver's fast budget too; other instance providers take no such option.
    assert fast['proposals.ransac_restarts'] == 2 and balanced['proposals.ransac_restarts'] == 5
    assert config.instances_options == {'ransac_restarts': 2}
    assert options.pipeline_config(options.resolve({'profile': 'fast', 'instances': 'external'})).instances_options == {}
    # A bag with masks swaps the proposals for them (replay, fleet): their options go too.
    from drisf_ros.cues import registry

    external = config.with_external_instances()
    assert (external.instances, external.instances_options) == ('external', {})
    assert registry.make_instances(external.instances, **external.instances_options).name == 'external'
    assert config.with_external_instances().solver == config.solver
    assert config.stereo == 'sgbm' and config.stereo_options == {'lr_check': False}
    assert options.pipeline_config(options.resolve({'profile': 'fast', 'stereo': 'psmnet'})).stereo_options == {}
    assert config.solver.gauss_newton.max_iterations == 20 and config.solver.ransac.restarts == 2
    with pytest.raises(ValueError, match="profile must be one of 'fast', 'balanced', 'accurate'; got 'turbo'"):
        options.resolve({'profile': 'turbo'})
    with pytest.raises(ValueError, match='unknown option'):
        options.resolve({'solver.speed': 1})


def test_the_node_declares_every_option_with_its_range():
    from drisf_ros.ros.params import PARAMETERS, declared_parameters

    assert set(options.BY_NAME) <= set(PARAMETERS)
    default, opts = PARAMETERS['solver.max_iterations']
    assert default == 20 and (opts['imin'], opts['imax']) == (1, 1000) and opts['read_only']
    assert declared_parameters('accurate')['solver.max_iterations'][0] == 50
    assert PARAMETERS['processing_scale'][1]['fmax'] == 1.0
    assert declared_parameters('fast')['solver.max_iterations'][0] == 20
    assert declared_parameters('fast')['max_gap'] == PARAMETERS['max_gap']  # node-only ones do not change
