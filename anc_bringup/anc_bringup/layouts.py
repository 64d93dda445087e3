"""The Foxglove layouts shipped with the package, built with the SDK's ``foxglove.layouts``.

- ``anc.json`` (live): the channels of ``anc_view`` (``anc_core.liveview.CHANNELS``):
  running NR per mic, EMSE, the error and disturbance spectra of the mic the ``mic``
  slider picks, drive levels against the output limit, the event log, the status and the
  session's configuration.
- ``anc_bag.json`` (a recorded bag): the same pictures from a bag's topics: the derived
  values ``anc_view`` republishes when it runs with ``--record`` (``view.REPUBLISHED``,
  Float32MultiArray), the nodes' /diagnostics (status and events) and /anc/config.
  The spectra are rows of :data:`BINS` bins (the view's Welch segment); the panels show
  mics 1 and 2.

``python -m anc_bringup.layouts`` writes both into ``anc_bringup/layouts/`` (a test checks
that the shipped files are what this module builds); :func:`shipped` finds them, installed
(``share/anc_bringup/layouts``) or in the source tree.
"""

from __future__ import annotations

import json
import os
import pathlib

import foxglove.layouts as fl

from anc_core.liveview import NPERSEG

BINS = NPERSEG // 2 + 1
NAMES = {'live': 'anc.json', 'bag': 'anc_bag.json'}
SOURCE_DIR = pathlib.Path(__file__).resolve().parents[1] / 'layouts'


def _series(value: str, label: str, by_index: bool = False, **kw) -> fl.PlotSeries:
    return fl.PlotSeries(value=value, label=label,
                         array_expansion='byIndex' if by_index else None, **kw)


def _time_plot(title: str, series: list, y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=series, x_axis_val='timestamp', y_axis_label=y_label, show_legend=True,
        legend_display='floating', time_window_mode='automatic'))


def _spectrum_plot(title: str, freq: str, series: list) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=series, x_axis_val='currentCustom', x_axis_path=fl.PlotXAxisPath(value=freq),
        x_axis_label='frequency (Hz)', y_axis_label='PSD (dB/Hz)', show_legend=True,
        legend_display='floating'))


def _split(direction: str, *items) -> fl.SplitContainer:
    return fl.SplitContainer(direction=direction, items=[
        fl.SplitItem(proportion=p, content=c) for p, c in items])


def live() -> fl.Layout:
    nr = _time_plot('NR per mic (last 1 s), dB', [
        _series('/anc/view/nr.nr_1s_db', 'mic', by_index=True),
        _series('/anc/view/nr.mean_nr_1s_db', 'all mics', line_style='dashed')], 'NR (dB)')
    emse = _time_plot('EMSE per mic (estimated), dB', [
        _series('/anc/view/nr.emse_db', 'mic', by_index=True)], 'EMSE (dB)')
    total = _time_plot('NR per mic since the start, dB', [
        _series('/anc/view/nr.nr_total_db', 'mic', by_index=True)], 'NR (dB)')
    spectrum = _spectrum_plot('Spectrum of the mic the slider picks (Welch, last 2 s)',
                              '/anc/view/spectrum.freq_hz[:]', [
        _series('/anc/view/spectrum.mics[$mic].error_db[:]', 'error'),
        _series('/anc/view/spectrum.mics[$mic].disturbance_db[:]', 'disturbance',
                line_style='dashed')])
    slider = fl.VariableSliderPanel(title='mic (0 = mic 1)', config=fl.VariableSliderConfig(
        global_variable_name='mic',
        slider_props=fl.VariableSliderProps(min=0, max=7, step=1)))
    drive = _time_plot('Drive per speaker, dB re the output limit', [
        _series('/anc/view/drive.peak_db_re_limit', 'peak', by_index=True),
        _series('/anc/view/drive.rms_db_re_limit', 'rms', by_index=True,
                line_style='dotted')], 'dB re limit')
    events = fl.TablePanel(title='Events (newest last)',
                           config=fl.TableConfig(topic_path='/anc/view/events.events'))
    status = fl.RawMessagesPanel(title='Status', config=fl.RawMessagesConfig(
        topic_path='/anc/view/status', expansion='all'))
    config = fl.RawMessagesPanel(title='Session configuration', config=fl.RawMessagesConfig(
        topic_path='/anc/view/config.session', expansion='all'))
    return fl.Layout(variables={'mic': 0}, content=_split(
        'row',
        (1.2, _split('column', (1, nr), (1, total), (1, emse))),
        (1.2, _split('column', (2, spectrum), (0.3, slider), (1.5, drive))),
        (1, _split('column', (1.2, events), (1, status), (1, config)))))


def bag() -> fl.Layout:
    def rows(r: int) -> str:
        return f'/anc/view/spectrum.data[{r * BINS}:{(r + 1) * BINS}]'

    nr = _time_plot('NR per mic (last 1 s), dB', [
        _series('/anc/view/nr_1s.data', 'mic', by_index=True)], 'NR (dB)')
    total = _time_plot('NR per mic since the start, dB', [
        _series('/anc/view/nr_total.data', 'mic', by_index=True)], 'NR (dB)')
    emse = _time_plot('EMSE per mic (estimated), dB', [
        _series('/anc/view/emse.data', 'mic', by_index=True)], 'EMSE (dB)')
    spectra = [_spectrum_plot(f'Spectrum of mic {m + 1} (Welch, last 2 s)', rows(0), [
        _series(rows(1 + 2 * m), 'error'),
        _series(rows(2 + 2 * m), 'disturbance', line_style='dashed')]) for m in range(2)]
    drive = _time_plot('Drive per speaker, dB re the output limit', [
        _series('/anc/view/drive_peak.data', 'peak', by_index=True),
        _series('/anc/view/drive_rms.data', 'rms', by_index=True, line_style='dotted')],
        'dB re limit')
    summary = fl.DiagnosticsSummaryPanel(title='Status and events',
                                         config=fl.DiagnosticsSummaryConfig(
                                             topic_to_render='/diagnostics'))
    detail = fl.DiagnosticsDetailPanel(title='Controller', config=fl.DiagnosticsDetailConfig(
        topic_to_render='/diagnostics', selected_name='anc_controller'))
    config = fl.RawMessagesPanel(title='Session configuration', config=fl.RawMessagesConfig(
        topic_path='/anc/config.data'))
    return fl.Layout(content=_split(
        'row',
        (1.2, _split('column', (1, nr), (1, total), (1, emse))),
        (1.2, _split('column', (1, spectra[0]), (1, spectra[1]), (1, drive))),
        (1, _split('column', (1.2, summary), (1.2, detail), (0.6, config)))))


def build() -> dict[str, dict]:
    """The layouts as JSON documents, by name."""
    return {'live': json.loads(live().to_json()), 'bag': json.loads(bag().to_json())}


def shipped() -> dict[str, pathlib.Path]:
    """The shipped layout files: installed under an AMENT_PREFIX_PATH prefix, else the
    source tree's."""
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        d = pathlib.Path(prefix, 'share', 'anc_bringup', 'layouts') if prefix else None
        if d is not None and all((d / n).is_file() for n in NAMES.values()):
            return {k: d / n for k, n in NAMES.items()}
    return {k: SOURCE_DIR / n for k, n in NAMES.items()}


def topics(doc) -> set[str]:
    """The topics a layout document names (every string that starts with a topic name, up
    to its first field, index or filter)."""
    out = set()

    def walk(v):
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, str) and v.startswith('/'):
            end = len(v)
            for ch in '.[{':
                i = v.find(ch)
                if i > 0:
                    end = min(end, i)
            out.add(v[:end])
    walk(doc)
    return out


def write(directory: pathlib.Path = SOURCE_DIR) -> list[pathlib.Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, doc in build().items():
        p = directory / NAMES[name]
        p.write_text(json.dumps(doc, indent=2) + '\n')
        out.append(p)
    return out


if __name__ == '__main__':
    for p in write():
        print(p)
