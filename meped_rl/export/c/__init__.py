"""C export of the DNN-CPG core (SPEC §2) for the ATmega2560 (avr-gcc) and the host (ctypes).

``render.write_c_export(core, out_dir, calibration, ...)`` writes a folder that builds as it is:

- ``dnn_cpg.c``, ``dnn_cpg.h``, ``dnn_cpg_pgm.h``: the runtime (copied from ``firmware/meped_dnn_cpg``);
- ``dnn_cpg_model.h``: generated here: sizes, the observation and command layouts (offsets of each
  field, from the metadata, so the C side follows whatever the core reads), the number formats,
  the weights in flash (``PROGMEM``) and the tanh / expm1 tables.

What runs where, and in which arithmetic (**[choose] by measurement**, ``benchmarks/firmware_sim.py``;
the AVR has no FPU: avr-gcc's float multiply-add costs ~195 cycles, its int16 widening one ~66, the
hand-written int8 x int16 one 24, measured in simavr):

- the motion encoder (command -> omega0, mu, embedding) in float, once per command change: omega0
  is integrated into the oscillator phase over thousands of steps, so it must be float-exact (a
  1e-4 relative error turns the 12th harmonic by ~2 rad over 1000 steps);
- the exact Hopf step in float, every step (n oscillators: cheap);
- the robot-state encoder and the complex MLP in fixed point, every step: weights int8 (default) or
  int16 with a power-of-two scale per output row (the largest weight of a row uses the full width,
  bounded so the int32 accumulator cannot overflow), int16 activations whose formats come from a
  calibration set (the largest magnitude seen times ``CALIBRATION_MARGIN``; values beyond saturate),
  the harmonics in the format their radius bound sqrt(mu_max) allows, tanh outputs in Q14;
- the complex layers in real arithmetic with the zero imaginary parts of the lifted embeddings
  dropped, the motion embedding's term of the first layer folded into a per-command bias, and of
  the last layer only the real rows, with the squash ``c + h tanh((r - c) / h)`` folded into its
  weights: the C code yields the joint targets in 1e-4 rad (``meped_rl.bridge.protocol`` units).

The weights are read through the core's forward semantics where its layout is internal: each complex
layer is probed with zero and unit inputs (in float64), so a change of how ``ComplexLinear`` stores
its weights does not change the export; ``extract`` then checks a float64 evaluation of what it read
against ``core.forward`` and refuses a core it does not reproduce.

Modules: ``graph`` (reading the core, float64 evaluation), ``quantize`` (formats and fixed-point
layers), ``render`` (the header and the export folder), ``host`` (the host build through ctypes),
``avr`` (the ATmega2560 build and its simavr run), ``closed_loop`` (C against torch in MuJoCo).
"""
