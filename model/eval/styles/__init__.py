"""``modiff eval-styles`` (``styles.cli``): does a styled bundle walk in the style it is asked for?

    python -m model.eval.styles --bundle DIR --data FILE.npz --out DIR --seeds 3

On the TEST takes of the training's split (``model.data.clips.split_data(data, (0.8, 0.1, 0.1), 0)``,
by take, stratified by content and style), per style and overall, for ``--seeds`` seeds:

1. **Style accuracy.** A small numpy style classifier (``StyleClassifier``: multinomial logistic
   regression or a one-hidden-layer MLP) on per-window features that are translation- and
   heading-invariant (``body_features``: joint positions in the local frame, their velocities,
   per-joint speed statistics; no root motion, which the controls set). It is trained on recorded
   TRAINING windows only; its kind and L2 weight are chosen on the recorded VALIDATION windows
   (``select_classifier``); the features are standardised on the training windows. Reported: its
   accuracy on recorded test windows (the reference) and on generated windows of each requested
   style (every test take's history and recorded controls, all styles requested from each), with
   confusion matrices (PNG), a shuffled-label control and a variant that also sees the root motion.
2. **Walking speed and cadence per style**, generated (requested style = the take's own) against
   recorded, on the walking takes: speed from the root trajectory (m/s; the controls set it, so it
   equals the recorded speed by construction), cadence from heel contacts (``cadence``: footsteps of
   ``metrics.footstep_onsets`` at ``CADENCE_V_TOL`` cm/s, alternating heels, steps per minute from
   the intervals between steps) and the speed the strides imply (stride length x cadence).
3. **20 s rollouts per style** under a fixed command sequence (walk, turn-left, walk, turn-right;
   ``model.runtime.commands`` at the bundle's fps and control sign, each style at its recorded
   walking speed): cadence in consecutive 5 s windows against the style's recorded cadence, the
   footstep rate of ``long_rollout.rate_check`` and the frames with a bone more than 15% off.
4. **GIFs**: all styles side by side under the same controls, and style changes mid-walk.

Every generation is measured twice: the network's own poses (foot lock off) and with the planted-foot
lock on (``footlock.FootLock`` primed with the history, as ``generate(foot_lock=True)``; what the
service serves when the manifest has ``foot_lock``).
Writes ``report.md``, ``report.json``, ``confusion_*.png``, ``styles_walk.gif``, ``style_change.gif`` and
``styles_recorded.gif`` (the recorded test walks of each style, for reference).

Modules, one concern each: ``takes`` (clips back into takes, the split), ``windows`` (windows and
their features), ``classifier`` (the numpy style classifier, confusion-matrix accuracies),
``generation`` (rows generated with and without the foot lock, sampler, seeds), ``accuracy`` (1),
``gait`` (2), ``rollout`` (3), ``figures`` (confusion PNGs, GIF rendering), ``gifs`` (4),
``report`` (report.json, report.md), ``evaluate`` (the four together), ``cli`` (the command).
"""
