"""The paper's studies, beside the campaign pipeline: the calibration of the presets to the
paper's tables (``calibration``), the paper's experiments (``paper``), the gain design
sweep (``gain_sweep``) and the validity of the sensitivity-based prediction (``validity``).
They call the engine directly and use none of the campaign spec, store or queue."""
