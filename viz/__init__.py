"""Looking at episodes: x–z animations (MP4, GIF, PNG stills) and Rerun recordings of
stored or freshly simulated episodes, with a model's one-step predictions beside the labels.

An application of `sims` (episodes, backends), `learning` (checkpoints, one-step prediction)
and `contactqp` (ground forces from predictions); nothing below it imports it. Heavy optional
packages (imageio + imageio-ffmpeg for MP4, rerun-sdk for .rrd) come with the `viz` extra
and are imported only by the function that needs them.
"""
