"""What the bo-ucb benchmarks share: the 6-D contextual problem (2 searched
parameters in [0, 1]^2, 4 context values in [0, 1]^4) and a keep-alive JSON client.
"""

import http.client
import json
import math
import urllib.parse

import numpy as np

A = np.array([[0.3, -0.2, 0.1, 0.25], [-0.1, 0.2, 0.3, -0.15]])


def centre(s):
    """The x around which the reward peaks at context s."""
    return 0.5 + A @ (np.asarray(s) - 0.5)


def reward(x, s):
    """f(x, s) = -||x - (0.5 + A (s - 0.5))||^2 + 0.1 sin(5 x0)."""
    return float(-np.sum((np.asarray(x) - centre(s)) ** 2) + 0.1 * math.sin(5 * x[0]))


class Api:
    """One keep-alive HTTP connection to the server; JSON in, JSON out."""

    def __init__(self, base):
        url = urllib.parse.urlparse(base)
        self.conn = http.client.HTTPConnection(url.hostname, url.port)

    def call(self, method, path, body=None):
        payload = None if body is None else json.dumps(body)
        headers = {"content-type": "application/json"} if body is not None else {}
        self.conn.request(method, path, payload, headers)
        response = self.conn.getresponse()
        text = response.read()
        if response.status >= 300:
            raise RuntimeError(f"{method} {path}: {response.status} {text[:300]!r}")
        return json.loads(text) if text else None
