"""The stages of :class:`~evperiscope.pipeline.Pipeline`, each ``(inputs, its config section, its state) -> (output, state)``.

decay (sparse time-scaled image, rectified pixels, fused threshold) -> segment (opening, dilation) ->
cluster (warm-started k-means, tracker) -> order (EKF-predicted association when tracking, the frame
layout's summed evidence before, angular order for symmetric frames): :mod:`.detect`; estimate (IPPE
first pose, then the EKF with gating; position-only for symmetric frames; detection-only for 1 or 2
rotors): :mod:`.estimate`.

Outputs are frozen records. The state that lives across windows is one explicit object per stage
(:class:`~.common.PipelineState` holds them), passed in and returned; the decay image and the EKF hold
large arrays and are updated in place. :class:`~.common.StageContext` is what the stages know of the
camera and the frame, fixed between two config changes.
"""
