"""A DecNet checkpoint's config is checked field by field, at its documented bounds: the
bound itself is accepted, one step beyond is refused with a message naming the field."""

import json
import re
import shutil

import pytest

from anc_core import checkpoint as store
from anc_core.checkpoint import CheckpointError
from anc_core.decnet import checkpoint

GOOD = {'K': 2, 'D': 64, 'H': 32, 'tau': 5, 'fs': 2000, 'scale': 1.0}
BOUNDS = {'K': (1, 64), 'D': (1, 4096), 'H': (1, 65536), 'tau': (0, 4096),
          'fs': (1, 384000)}


@pytest.mark.parametrize('field', list(BOUNDS))
def test_each_integer_field_at_and_past_its_bounds(field):
    lo, hi = BOUNDS[field]
    for ok in (lo, hi):
        checkpoint.check_config({**GOOD, field: ok}, None, 'm')
    for bad in (lo - 1, hi + 1, float(lo), True, None, str(lo)):
        with pytest.raises(CheckpointError, match=f'^m: config {field} must be an integer '
                                                  f'in {lo}..{hi}'):
            checkpoint.check_config({**GOOD, field: bad}, None, 'm')


def test_the_output_scale_is_a_finite_positive_number():
    for ok in (1e-12, 1, 3.5):
        checkpoint.check_config({**GOOD, 'scale': ok}, None, 'm')
    for bad in (0, -1.0, float('inf'), float('nan'), True, '1', None):
        with pytest.raises(CheckpointError, match='^m: config scale must be'):
            checkpoint.check_config({**GOOD, 'scale': bad}, None, 'm')
    with pytest.raises(CheckpointError, match='must be a JSON object'):
        checkpoint.check_config([GOOD], None, 'm')


def test_the_config_must_fit_the_path_set(room):
    pd = int(room.direct_delays()['primary'].min())
    checkpoint.check_config({**GOOD, 'tau': pd - 1}, room, 'm')
    for bad, words in (({'tau': pd}, 'must be below the primary'),
                       ({'K': 3}, 'has K = 3'), ({'fs': 4000}, 'trained at fs 4000')):
        with pytest.raises(CheckpointError, match=words):
            checkpoint.check_config({**GOOD, **bad}, room, 'm')


def _meta_file(d, meta):
    d.mkdir(parents=True, exist_ok=True)
    (d / checkpoint.META).write_text(json.dumps(meta))
    return d / checkpoint.META


def test_checkpoint_adopt_plant_records_a_missing_plant_once_in_the_cache_only(tmp_path):
    """adopt_plant amends decnet.json of a model in the first-use cache that lacks the
    measured plant, or holds one whose band an older rule chose, and says so (True); a
    plant already there is kept (False, the file untouched), and so is any checkpoint
    outside the cache or one that cannot be read."""
    from anc_core.cache import cache_dir
    meta = {'config': GOOD, 'paths_name': 'room'}
    d = cache_dir() / 'decnet-adopt-plant-test'
    shutil.rmtree(d, ignore_errors=True)
    mf = _meta_file(d, meta)
    try:
        assert checkpoint.adopt_plant(d, {'band_hz': [60.0, 900.0]}) is True
        assert json.loads(mf.read_text()) == {**meta, 'decoupled_plant':
                                              {'band_hz': [60.0, 900.0]}}
        before = mf.read_bytes()
        assert checkpoint.adopt_plant(str(d), {'band_hz': [1.0, 2.0]}) is False
        assert mf.read_bytes() == before
        # a band an older rule chose is replaced by the current rule's; the same rule's
        # is kept
        new = {'band_hz': [50.0, 1000.0], 'band_rule': 2}
        assert checkpoint.adopt_plant(d, new) is True
        assert json.loads(mf.read_text())['decoupled_plant'] == new
        assert checkpoint.adopt_plant(d, {'band_hz': [1.0, 2.0], 'band_rule': 2}) is False
        assert json.loads(mf.read_text())['decoupled_plant'] == new
        mf.write_text('{not json')
        assert checkpoint.adopt_plant(d, {'band_hz': [60.0, 900.0]}) is False
        assert mf.read_text() == '{not json'
        mf.unlink()
        assert checkpoint.adopt_plant(d, {'band_hz': [60.0, 900.0]}) is False
        assert not mf.exists()
    finally:
        shutil.rmtree(d, ignore_errors=True)
    mine = _meta_file(tmp_path / 'mine', meta)  # the user's own checkpoint: never edited
    assert checkpoint.adopt_plant(tmp_path / 'mine', {'band_hz': [60.0, 900.0]}) is False
    assert json.loads(mine.read_text()) == meta


def test_checkpoint_cache_builds_into_new_nested_and_shared_parents(tmp_path):
    """cached() builds a model directory whose parents do not exist yet, then a second
    model beside it (the parent exists now), and returns a built one without building."""
    built = []

    def build(tmp):
        built.append(tmp)
        for f in (checkpoint.WEIGHTS, checkpoint.META):
            (tmp / f).write_text('x')

    one, two = tmp_path / 'a' / 'b' / 'm1', tmp_path / 'a' / 'b' / 'm2'
    assert store.cached(one, 'decnet', build) == one
    assert store.cached(two, 'decnet', build) == two
    assert store.cached(one, 'decnet', build) == one
    assert len(built) == 2
    for d in (one, two):
        assert (d / checkpoint.WEIGHTS).is_file() and (d / checkpoint.META).is_file()
    assert sorted(p.name for p in one.parent.iterdir()) == ['m1', 'm2']  # no temporaries


def test_checkpoint_needs_both_files(tmp_path):
    """A directory with the weights but no decnet.json, or the JSON but no weights, is
    no checkpoint: refused with the loader's own error, naming both files."""
    for present in (checkpoint.WEIGHTS, checkpoint.META):
        d = tmp_path / present
        d.mkdir()
        (d / present).write_text('{}')
        with pytest.raises(CheckpointError, match=r'no decnet checkpoint \(decnet.safetensors '
                                                  r'and decnet.json needed\)'):
            checkpoint.load(d)


def test_checkpoint_of_another_set_is_refused_naming_both_sets_alike(room):
    """The refusal names the trained set and the given one by short hashes of the same
    length (prefixes of their SHA-256, to compare side by side), and counts the other sets
    a checkpoint was trained on only when there are any."""
    other = 'f' * 64
    for trained_on, more in (([], ''), ([{'name': 'seat', 'sha256': other}], ''),
                             ([{'name': 'seat', 'sha256': other},
                               {'name': 'seat2', 'sha256': 'e' * 64}], '; and 1 more')):
        meta = {'paths_sha256': other, 'paths_name': 'seat', 'trained_on': trained_on}
        with pytest.raises(CheckpointError) as exc:
            store.check_paths(meta, room, False, 'm')
        msg = str(exc.value)
        shas = re.findall(r'sha256 ([0-9a-f]+)', msg)
        assert len(shas) == 2 and len(shas[0]) == len(shas[1]) >= 8, msg
        assert other.startswith(shas[0]) and room.digest().startswith(shas[1])
        assert f'sha256 {shas[0]}{more}), not for ' in msg, msg
        store.check_paths(meta, room, True, 'm')  # allowed explicitly


def test_the_tensor_hash_covers_every_tensors_name_shape_and_bytes():
    """tensors_sha256 changes with any tensor's bytes, name, dtype or shape, and not with
    the order the tensors are given in."""
    import numpy as np
    a = {'W1': np.zeros((2, 3), np.float32), 'b1': np.ones(3, np.float32)}
    h = store.tensors_digest(a)
    assert store.tensors_digest(dict(reversed(list(a.items())))) == h
    for other in ({**a, 'b1': np.array([1, 1, 2], np.float32)},
                  {'W1': a['W1'], 'b2': a['b1']},
                  {**a, 'W1': a['W1'].reshape(3, 2)},
                  {**a, 'b1': a['b1'].astype(np.float64)}):
        assert store.tensors_digest(other) != h


def test_an_unhashed_checkpoint_warns_and_says_whether_the_cache_now_records_it(tmp_path,
                                                                             capsys):
    """A checkpoint written before checkpoints were hashed loads with a warning; only one
    in the first-use cache gets its hash recorded, and only then does the warning say so."""
    import numpy as np

    from anc_core.cache import cache_dir
    tensors = {'w': np.arange(4, dtype=np.float32)}
    for d, cached in ((cache_dir() / 'decnet-unhashed-warning-test', True),
                      (tmp_path / 'mine', False)):
        shutil.rmtree(d, ignore_errors=True)
        try:
            store.save(d, tensors, {'paths_name': 'room'})
            mf = d / 'decnet.json'
            meta = json.loads(mf.read_text())
            del meta['tensors_sha256']
            mf.write_text(json.dumps(meta))
            capsys.readouterr()
            store.load_raw(d)
            err = capsys.readouterr().err
            assert 'has no tensors_sha256' in err
            assert ('the first-use cache now records their hash' in err) is cached
            assert ('tensors_sha256' in json.loads(mf.read_text())) is cached
        finally:
            if cached:
                shutil.rmtree(d, ignore_errors=True)


def test_the_epoch_cap_of_first_use_trainings_is_read_checked_and_keyed(monkeypatch, room):
    """$ANC_DECNET_EPOCHS caps the epochs of a first-use training and of a retraining
    (the suite sets 0: the initialization, untrained), a bad value is refused naming the
    variable, and a capped training is cached under a key of its own (never served as the
    full one)."""
    from anc_core.decnet import config
    monkeypatch.setenv(config.EPOCHS_ENV, '3')
    assert config.train_config().epochs == 3
    assert config.train_config('some/net').epochs == 3
    assert config.train_config('some/net').patience == config.RETRAIN_PATIENCE
    monkeypatch.setenv(config.EPOCHS_ENV, '0')
    assert config.train_config().epochs == 0
    capped = config.cache_key(room, config.default_config(room), config.train_config())
    monkeypatch.setenv(config.EPOCHS_ENV, '1000')  # a cap above the training's own: none
    assert config.train_config().epochs == config.TrainConfig().epochs
    monkeypatch.delenv(config.EPOCHS_ENV)
    assert config.train_config() == config.TrainConfig()
    full = config.cache_key(room, config.default_config(room), config.train_config())
    assert capped != full
    for bad in ('-1', 'two', '1.5'):
        monkeypatch.setenv(config.EPOCHS_ENV, bad)
        with pytest.raises(ValueError, match=config.EPOCHS_ENV):
            config.train_config()


def test_a_checkpoint_is_saved_into_a_directory_whose_parents_do_not_exist(tmp_path):
    """``anc train decnet --out runs/new/dir``: the directories are made, and the weights
    and metadata read back as written (hash checked)."""
    import numpy as np

    out = tmp_path / 'runs' / 'new' / 'dir'
    w = {'a': np.arange(6, dtype=np.float32).reshape(2, 3)}
    store.save(out, w, {'config': GOOD}, name='decnet')
    tensors, meta = store.load_raw(out, 'decnet')
    assert np.array_equal(tensors['a'], w['a']) and meta['config'] == GOOD
