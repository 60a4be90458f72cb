"""C export of the DNN-CPG core (SPEC §2) for the ATmega2560 (avr-gcc) and the host (ctypes).

``render.write_c_export(core, out_dir, calibration, ...)`` writes a folder that builds as it is:

- ``dnn_cpg.c``, ``dnn_cpg.h``, ``dnn_cpg_pgm.h``: the runtime (copied from ``firmware/meped_dnn_cpg``);
- ``dnn_cpg_model.h``: generated here: sizes, the observation and command layouts (offsets of each
  field, from the metadata, so the C side follows whatever the core reads), the command ranges when
  given, the number formats, the weights in flash (``PROGMEM``), the tanh / expm1 tables, the harmonics'
  phase table and the motion table, and the settings of the stance gate the motion firmware applies after the
  policy (``DNN_CPG_STANCE_*``: ``render.stance_gate``, ``meped_rl.bridge.firmware_model.StanceGateSpec``);
- ``SHA256SUMS``: the SHA-256 of those four files (``sha256sum -c``); the host and AVR builds
  (``host``, ``avr``) compile nothing that does not match it.

What runs where, and in which arithmetic (**[choose]** by measurement, ``benchmarks/firmware_sim.py``,
simavr, ATmega2560 at 16 MHz; figures for the default architecture of ``recipes/configs/pretrain.yaml``,
pre-trained, docs/RESULTS.md):

- **the command** (``dnn_cpg_set_command``, when it differs from the one in effect; 87 k cycles): the motion
  encoder is not run but read from a table of its outputs (``omega0``, ``mu``, the motion embedding) on a grid
  over the command box, multilinear between the nodes (``table``: 33 x 33 nodes for ``[v_forward, yaw_rate]``,
  44 kB of flash, nodes placed where the encoder bends; 17 k cycles), then the Hopf coefficients and the
  motion embedding's term of the first complex layer (int16 weights, 66 k). The step that follows runs on it:
  a new command changes the joint targets at the next step. The float encoder (5 376 multiply-adds of ~270
  cycles) takes 1.4 M cycles (run in slices between steps, a command takes effect 49 steps late); in fixed
  point it would take ~140 k cycles (int16 weights) on top of the step. What the table costs in accuracy (its error
  against the float encoder is recorded in the published metadata): between its nodes ``omega0`` is off by up
  to 0.019 rad/s, so the gait's phase drifts from the float encoder's while a command is held;
- **the step** (``dnn_cpg_step``, 165 k cycles = 10.3 ms with the terms of the observation's leading joint fields
  computed before it, ``dnn_cpg_prepare``, 24 k cycles, as the firmware does between steps; 188 k without; with a new
  command 15.8 ms, the first step after a (re)start 15.7 ms): the exact Hopf step (every harmonic shares one float
  radius; the k-th has the phase k phi, phi a 32-bit fraction of a turn advanced by omega0 dt, 4.5 k cycles) and the
  harmonics' term of the first complex layer, which is ``r G(phi)``: ``G`` is read from a table of 128 phases over one
  turn with a Catmull-Rom cubic (``quantize.phase_table``, 33 kB; four multiply-adds a row in assembly, 25 k cycles;
  the complex product over the 12 harmonics takes 88 k). Then the robot-state encoder and the rest of the complex MLP
  in fixed point: int8 weights (int16 in the last layer) with a power-of-two scale per output row, int16 activations,
  32-bit accumulators; an AVR assembly kernel over a whole layer, four rows per activation load, on offset-binary
  operands (unsigned products: no sign extension): 14 cycles per row and column with int8 weights, 26 with int16, plus
  8 per column and ~130 per four rows. tanh / expm1 by 257-entry table with linear interpolation (assembly, ~60 cycles
  a row); the squash folded into the last layer: targets in 1e-4 rad counts (``meped_rl.bridge.protocol`` units). int8
  weights in the last layer would save 0.8 ms but moved the pre-trained core's targets by 0.016 rad; int16 everywhere
  takes 13.4 ms (both with the joint terms prepared).

Measured against the specification, the torch core with its motion encoder tabulated
(``table.tabulated_core``, what the C computes up to its fixed-point arithmetic): 0.0014 rad over 1000
closed-loop MuJoCo steps; against the torch core itself 0.014 rad under the export validation's changing
commands, 0.064 rad at a command held for 20 s (the phase drift), the walking speed within 3 %
(``benchmarks/firmware_sim.py``'s ``closed_loop``).

Fixed-point formats: weights per row scaled by 2^facc (the largest at full width, bounded so the
accumulator cannot overflow for any input in its format's range: the tanh outputs' Q14, the
harmonics' radius bound sqrt(mu_max)); activations in int16 with formats from a calibration set
(the largest magnitude seen times ``CALIBRATION_MARGIN``; values beyond saturate), the motion embedding in the
motion table's. The complex layers run in real arithmetic with the zero imaginary parts of the lifted
embeddings dropped; the first complex layer is quantised in parts added in its robot-embedding part's row
formats (the harmonics' phase table, the motion embedding's term shifted there per command, the bias), and of
the last layer only the real rows, with the squash ``c + h tanh((r - c) / h)`` folded into its weights.

The weights are read through the core's forward semantics where its layout is internal: each complex
layer is probed with zero and unit inputs (in float64), so a change of how ``ComplexLinear`` stores
its weights does not change the export; ``extract`` then checks a float64 evaluation of what it read
against ``core.forward`` and refuses a core it does not reproduce.

Modules: ``graph`` (reading the core, float64 evaluation), ``quantize`` (formats, fixed-point layers,
the kernels' tables, the phase table), ``table`` (the motion table and its specification), ``render`` (the
header, the export folder), ``host`` (the host build through ctypes), ``avr`` (the ATmega2560 build, its simavr
run and stage profile), ``closed_loop`` (C against torch in MuJoCo), ``publish`` (the ``c`` format of
``recipes/export.py``).
"""
