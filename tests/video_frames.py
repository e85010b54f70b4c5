"""Reading a written video back for the tests (test helper): every frame, as RGB uint8.

cv2 reports no frame count for some containers (mp4v in .mp4), so the frames are counted by
reading them all.
"""

import cv2


def read_rgb_frames(path):
  """[H, W, 3] RGB frames of the video at `path`, in order."""
  cap = cv2.VideoCapture(str(path))
  assert cap.isOpened(), path
  frames = []
  while True:
    ok, frame = cap.read()
    if not ok:
      break
    frames.append(frame[..., ::-1])
  cap.release()
  return frames
