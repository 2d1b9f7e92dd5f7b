"""Pictures of the ground truth (``sgprep viz``) and the static HTML report (``sgprep report``).

Images are drawn with OpenCV/numpy; plots need matplotlib (``pip install 'sgprep[viz]'``). Every
object keeps one colour in every picture of every scan of its room (:func:`colors.object_color`).
"""
