"""C export of the DNN-CPG core (SPEC §2) for the ATmega2560 (avr-gcc) and the host (ctypes).

``render.write_c_export(core, out_dir, calibration, ...)`` writes a folder that builds as it is:

- ``dnn_cpg.c``, ``dnn_cpg.h``, ``dnn_cpg_pgm.h``: the runtime (copied from ``firmware/meped_dnn_cpg``);
- ``dnn_cpg_model.h``: generated here: sizes, the observation and command layouts (offsets of each
  field, from the metadata, so the C side follows whatever the core reads), the command ranges when
  given, the number formats, the weights in flash (``PROGMEM``), the tanh / expm1 / sine tables, the
  motion encoder's schedule;
- ``SHA256SUMS``: the SHA-256 of those four files (``sha256sum -c``); the host and AVR builds
  (``host``, ``avr``) compile nothing that does not match it.

What runs where, and in which arithmetic (**[choose] by measurement**, ``benchmarks/firmware_sim.py``,
simavr, ATmega2560 at 16 MHz; figures for the default architecture of ``recipes/configs/pretrain.yaml``,
pre-trained):

- **the step** (``dnn_cpg_step``, 153 k cycles = 9.6 ms, of which: observation to fixed point 7 k,
  robot-state encoder 57 k, the first complex layer's robot-embedding part 54 k, the last layer and
  the targets 34 k): the robot-state encoder and the complex MLP in fixed point, int8 weights
  (int16 in the last layer) with a power-of-two scale per output row, int16 activations, 32-bit
  accumulators. The multiply-adds are an AVR assembly kernel over a whole layer (``dnn_cpg.c``),
  four rows per activation load, on offset-binary operands (unsigned products: no sign extension):
  14 cycles per row and column with int8 weights, 26 with int16, plus 8 per column and ~130 per
  four rows; avr-gcc's own widening multiply-add took ~66, the previous two-row kernel 20.5 per
  weight. tanh / expm1 by 257-entry table with linear interpolation (assembly, ~60 cycles a row;
  avr-gcc's code 150); the squash folded into the last layer: targets in 1e-4 rad counts
  (``meped_rl.bridge.protocol`` units). int8 weights in the last layer would save 0.8 ms but moved
  the pre-trained core's targets by 0.016 rad; int16 everywhere takes 13.5 ms.
- **between steps** (``dnn_cpg_background``, 5.9 ms, after the targets are out): the next step's
  observation-independent part: the exact Hopf step (7 k cycles) and the harmonics' term of the
  first complex layer (87 k; the complex product in three multiplies, A over x + y, B over y, C
  over x, instead of four). Every harmonic obeys the same radial equation from the same on-cycle
  start, so they share one float radius (the Hopf decay and growth exact); the k-th harmonic's
  phase is k phi, phi a 32-bit fraction of a turn advanced by omega0 dt (wraps exactly), cos / sin
  from a 1025-entry Q15 sine table with linear interpolation. Its weights are int16 (int8 there
  alone moved the pre-trained core's targets by 0.012 rad), through a kernel without the low x low
  byte products (20 cycles a weight; their mean is in the bias).
- **the motion encoder** (command -> omega0, mu, embedding) in **float**: omega0 is integrated into
  the oscillator phase over thousands of steps, so it must be float-exact (int16 weights and
  activations give omega0 errors up to 3e-4 rad/s: 0.07 rad of the 12th harmonic's phase over
  1000 steps). It runs in the background, in slices of ``render.ENCODER_SLICE_MACS`` float
  multiply-adds (~270 cycles each) per control period, after the step: a new command takes effect
  ``DNN_CPG_ENCODER_SLICES`` steps later (49 for the default core, 0.98 s), the CPG running on the
  previous command meanwhile; no step waits for it (the worst step across a command change is the
  steady one, 9.6 ms; a period's work at most 18.3 ms of the 20). A command given meanwhile waits
  for the current encoding (a ramp is followed in steps). The motion embedding's term of the first
  complex layer (int16 weights, 0.010 rad with int8) takes the last two slices; the embedding
  itself stays float (with the trunk's output in int16 the export's validation measured 0.011 rad). Specification:
  ``meped_rl.bridge.firmware_model.MotionEncoderSchedule``. Only a (re)start encodes at once, in
  its first step (~135 ms: before it the servos are off or holding).

Measured against the torch core (pre-trained default core): 0.0014 rad over 1000 closed-loop MuJoCo
steps, speed 1.005 x, no falls (``benchmarks/c_policy_closed_loop.py``); the previous runtime
(int8 everywhere but the last layer) 0.0127 rad.

Fixed-point formats: weights per row scaled by 2^facc (the largest at full width, bounded so the
accumulator cannot overflow for any input in its format's range: the tanh outputs' Q14, the
harmonics' radius bound sqrt(mu_max)); activations in int16 with formats from a calibration set
(the largest magnitude seen times ``CALIBRATION_MARGIN``; values beyond saturate). The complex
layers run in real arithmetic with the zero imaginary parts of the lifted embeddings dropped; the
first complex layer is quantised in three parts, each with its own row formats (harmonics with the
bias, robot embedding, motion embedding: their terms are shifted to the robot part's format at run
time), and of the last layer only the real rows, with the squash ``c + h tanh((r - c) / h)``
folded into its weights.

The weights are read through the core's forward semantics where its layout is internal: each complex
layer is probed with zero and unit inputs (in float64), so a change of how ``ComplexLinear`` stores
its weights does not change the export; ``extract`` then checks a float64 evaluation of what it read
against ``core.forward`` and refuses a core it does not reproduce.

Modules: ``graph`` (reading the core, float64 evaluation), ``quantize`` (formats, fixed-point layers,
the kernels' tables), ``render`` (the header, the export folder, the encoder's schedule), ``host``
(the host build through ctypes), ``avr`` (the ATmega2560 build, its simavr run and stage profile),
``closed_loop`` (C against torch in MuJoCo), ``publish`` (the ``c`` format of ``recipes/export.py``).
"""
