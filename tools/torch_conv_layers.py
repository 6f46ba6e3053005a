"""Times each convolution of the pose net (DESIGN.md §3) alone in PyTorch, forward only, on a
504x378 triplet at one thread: the reference for `sanerf-bench pose-net --layers`.
Usage: python3 tools/torch_conv_layers.py [--threads T] [--reps N]"""
import argparse
import statistics
import time

import torch

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("--threads", type=int, default=1)
parser.add_argument("--reps", type=int, default=15)
args = parser.parse_args()
torch.set_num_threads(args.threads)
channels = [9, 16, 32, 64, 128, 256, 256, 256]
kernels = [7, 5, 3, 3, 3, 3, 3]
x = torch.rand(1, 9, 378, 504) * 2 - 1
with torch.no_grad():
    for i, k in enumerate(kernels):
        conv = torch.nn.Conv2d(channels[i], channels[i + 1], k, stride=2, padding=(k - 1) // 2)
        for _ in range(3):
            y = conv(x)
        times = []
        for _ in range(args.reps):
            t = time.perf_counter()
            y = conv(x)
            times.append(time.perf_counter() - t)
        print(f"layer {i} {channels[i]}->{channels[i + 1]} k{k} out {tuple(y.shape[1:])}: "
              f"forward {1e3 * statistics.median(times):.2f} ms")
        x = torch.relu(y)
