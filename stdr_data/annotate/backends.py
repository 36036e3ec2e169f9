"""VLM backends: any OpenAI-compatible chat-completions server, or local Hugging Face Qwen3-VL.

Both take OpenAI-style messages (text parts and `image_url` parts with data URLs) and return the
answer text. Transport problems (connection refused, timeouts, 5xx, 429) are retried with
exponential back-off; when retries are exhausted a `BackendUnavailable` says so, and nothing is
written. What the model *says* is validated elsewhere (answers.py).
"""

from __future__ import annotations

import base64
import io
import logging
import os
import time
from typing import Protocol

log = logging.getLogger(__name__)


class BackendUnavailable(RuntimeError):
    """The VLM could not be reached or kept failing; the message names the server and the reason."""


class VLMBackend(Protocol):
    model: str

    def complete(self, messages: list[dict], *, max_tokens: int = 1024) -> str: ...


class OpenAIChatBackend:
    """POST {url}/chat/completions (vLLM, SGLang, Ollama, LM Studio, OpenAI...)."""

    def __init__(self, url: str, model: str, *, api_key_env: str = "OPENAI_API_KEY", timeout: float = 120.0,
                 retries: int = 3, backoff: float = 1.0, temperature: float = 0.0) -> None:
        import httpx

        self.url = url.rstrip("/")
        self.model = model
        self.retries = retries
        self.backoff = backoff
        self.temperature = temperature
        headers = {"Content-Type": "application/json"}
        if key := os.environ.get(api_key_env):
            headers["Authorization"] = f"Bearer {key}"
        self._client = httpx.Client(timeout=timeout, headers=headers)

    def complete(self, messages: list[dict], *, max_tokens: int = 1024) -> str:
        import httpx

        body = {"model": self.model, "messages": messages, "temperature": self.temperature,
                "max_tokens": max_tokens}
        endpoint = f"{self.url}/chat/completions"
        problem = ""
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(self.backoff * 2 ** (attempt - 1))
            try:
                r = self._client.post(endpoint, json=body)
            except httpx.TimeoutException:
                problem = "timed out"
            except httpx.TransportError as e:
                problem = f"unreachable ({e.__class__.__name__}: {e})"
            else:
                if r.status_code == 200:
                    try:
                        return r.json()["choices"][0]["message"]["content"] or ""
                    except (ValueError, KeyError, IndexError, TypeError):
                        problem = f"answered something that is not a chat completion: {r.text[:200]!r}"
                elif r.status_code == 429 or r.status_code >= 500:
                    problem = f"HTTP {r.status_code}: {r.text[:200]}"
                else:
                    raise BackendUnavailable(f"{endpoint} refused the request: HTTP {r.status_code}: {r.text[:300]}")
            log.warning("VLM request to %s failed (%s), attempt %d/%d", endpoint, problem, attempt + 1,
                        self.retries + 1)
        raise BackendUnavailable(f"{endpoint} {problem} after {self.retries + 1} attempts")

    def close(self) -> None:
        self._client.close()


class TransformersQwenVLBackend:
    """Local Qwen3-VL through Hugging Face transformers (`pip install 'stdr[vlm-local]'`).

    Downloads the weights from the Hub on first use (or reads a local path). Not exercised in this
    repository's tests: the machines that run them cannot download model weights.
    """

    def __init__(self, model: str = "Qwen/Qwen3-VL-4B-Instruct", device: str = "auto",
                 dtype: str = "auto") -> None:
        try:
            from transformers import AutoModelForImageTextToText, AutoProcessor
        except ImportError as e:
            raise BackendUnavailable("the local VLM backend needs transformers: pip install 'stdr[vlm-local]'") from e
        self.model = model
        self.processor = AutoProcessor.from_pretrained(model)
        self.net = AutoModelForImageTextToText.from_pretrained(model, torch_dtype=dtype, device_map=device)

    @staticmethod
    def _to_hf(messages: list[dict]) -> list[dict]:
        from PIL import Image

        out = []
        for m in messages:
            if isinstance(m["content"], str):
                out.append({"role": m["role"], "content": [{"type": "text", "text": m["content"]}]})
                continue
            parts = []
            for p in m["content"]:
                if p["type"] == "image_url":
                    data = base64.b64decode(p["image_url"]["url"].split(",", 1)[1])
                    parts.append({"type": "image", "image": Image.open(io.BytesIO(data)).convert("RGB")})
                else:
                    parts.append(p)
            out.append({"role": m["role"], "content": parts})
        return out

    def complete(self, messages: list[dict], *, max_tokens: int = 1024) -> str:
        import torch

        inputs = self.processor.apply_chat_template(self._to_hf(messages), tokenize=True, add_generation_prompt=True,
                                                    return_dict=True, return_tensors="pt").to(self.net.device)
        with torch.no_grad():
            out = self.net.generate(**inputs, max_new_tokens=max_tokens, do_sample=False)
        new = out[:, inputs["input_ids"].shape[1]:]
        return self.processor.batch_decode(new, skip_special_tokens=True)[0]

    def close(self) -> None:
        pass
