"""Using what was trained: loading policies, evaluation and kept evaluations, the one-sentence results,
replay and video, ONNX export, bundles, the demo agent, the TensorBoard writer, statistics for Compare.
"""
