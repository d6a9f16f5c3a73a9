"""Progress bars redraw with '\\r' only on a terminal; a file or a pipe gets whole lines."""

import io

from clvit.progress import LineProgress, progress_bar


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_file_gets_one_plain_line_per_every_items_and_one_at_the_end():
    stream = io.StringIO()
    for _ in progress_bar(range(25), desc="synth", unit="frame", stream=stream, every=10):
        pass
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    # 10 and 20 reached while running, 25 when it closes: three lines, by hand.
    assert [line.split(",")[0] for line in lines] == ["synth: 10/25 frame", "synth: 20/25 frame", "synth: 25/25 frame"]


def test_update_driven_bar_without_a_total_and_its_postfix():
    stream = io.StringIO()
    with progress_bar(desc="detect", unit="frame", stream=stream, every=2) as bar:
        for _ in range(5):
            bar.update(1)
        bar.set_postfix(loss="0.5")
    lines = stream.getvalue().splitlines()
    assert [line.split(",")[0] for line in lines] == ["detect: 2 frame", "detect: 4 frame", "detect: 5 frame"]
    assert lines[-1].endswith("loss=0.5")


def test_default_every_is_a_tenth_of_the_total():
    assert LineProgress(total=200).every == 20 and LineProgress(total=12).every == 2
    assert LineProgress(total=5).every == 1
    assert LineProgress().every == 100


def test_epoch_bars_in_a_log_stay_silent_and_disabled_bars_write_nothing():
    quiet, off = io.StringIO(), io.StringIO()
    for _ in progress_bar(range(30), desc="epoch 1/2", stream=quiet, every=0, leave=False):
        pass
    for _ in progress_bar(range(30), desc="x", stream=off, enabled=False):
        pass
    for _ in progress_bar(range(3), desc="x", stream=Terminal(), enabled=False):
        pass
    assert quiet.getvalue() == "" and off.getvalue() == ""


def test_a_terminal_gets_the_redrawn_bar():
    stream = Terminal()
    for _ in progress_bar(range(3), desc="synth", stream=stream):
        pass
    assert "\r" in stream.getvalue() and "3/3" in stream.getvalue()


def test_synth_and_training_write_no_carriage_return_to_a_pipe(synthetic_root, tmp_path, capsys):
    from conftest import TINY_CLVIT

    from clvit.data.synth import write_dataset
    from clvit.train import TrainConfig, train

    write_dataset(tmp_path / "d", ["spain"], per_site=3, size=(64, 48), seed=0, progress=True)
    err = capsys.readouterr().err
    assert "\r" not in err and err.splitlines()[-1].startswith("synth: 3/3 frame")
    train(
        TrainConfig(
            data=str(synthetic_root),
            train_sites=["florida"],
            val_site=None,
            out=str(tmp_path / "run"),
            size=(128, 72),
            epochs=1,
            batch=4,
            model_kwargs=TINY_CLVIT,
            progress=True,
        )
    )
    out, err = capsys.readouterr()
    assert "\r" not in out + err
    assert out == ""  # stdout is for --json's one document
    assert [line for line in err.splitlines() if '"epoch"' in line] == [err.splitlines()[-1]]  # one line, the epoch's
    assert '"epoch": 1' in err
