"""The real-weights path of the student: a local model directory with the model's own tokenizer and chat
template. No Qwen weights can be downloaded here, so the test writes a directory in the real formats
(``save_pretrained`` of a tiny Qwen3-VL, a fast tokenizer with a Qwen-style chat template, a
``preprocessor_config.json``) and loads it through ``pretrained_path``."""

import json

import pytest
import torch

from fvla_rl.models.heads import head_config
from fvla_rl.models.student import AdapterConfig, BackboneConfig, StudentConfig, StudentVLA, tiny_qwen3_vl_config
from tests.models.conftest import current_pixels

SPECIAL = {
    "<|im_start|>": 504,
    "<|im_end|>": 505,
    "<pad>": 506,
    "<unk>": 507,
    "<|image_pad|>": 508,
    "<|video_pad|>": 509,
    "<|vision_start|>": 510,
    "<|vision_end|>": 511,
}
# Qwen-VL's template, reduced to what a user turn with images and text renders
TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% for c in m['content'] %}{% if c['type'] == 'image' %}"
    "<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ c['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    from tokenizers import Regex, Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen3VLForConditionalGeneration

    d = tmp_path_factory.mktemp("qwen_tiny")
    torch.manual_seed(0)
    Qwen3VLForConditionalGeneration(tiny_qwen3_vl_config(32, 2)).save_pretrained(d)
    vocab = {chr(c): i for i, c in enumerate(range(32, 127))} | {"\n": 95} | SPECIAL
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex("."), "isolated")
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", additional_special_tokens=list(SPECIAL)
    )
    fast.chat_template = TEMPLATE
    fast.save_pretrained(d)
    (d / "preprocessor_config.json").write_text(
        json.dumps({"image_mean": [0.4, 0.5, 0.6], "image_std": [0.2, 0.25, 0.3]})
    )
    return d


def config(model_dir):
    return StudentConfig(
        backbone=BackboneConfig(preset="tiny", pretrained_path=str(model_dir), image_size=64, align_layer=1),
        adapter=AdapterConfig(width=16, out_dim=16, num_queries=6, layers=1, heads=2),
        head=head_config("flow", width=16, heads=2, horizon=4, depth=1),
    )


def test_pretrained_path_prompts_through_the_models_chat_template(model_dir):
    student = StudentVLA(config(model_dir)).eval()
    bb = student.backbone
    ids, mask, _ = bb.build_input_ids(["push"], 2)
    text = "".join(bb.text_tokenizer.tok.convert_ids_to_tokens(ids[0][mask[0].bool()].tolist()))
    image = "<|vision_start|>" + "<|image_pad|>" * bb.tokens_per_image + "<|vision_end|>"
    assert text == f"<|im_start|>user\n{image}{image}push<|im_end|>\n<|im_start|>assistant\n"
    # the model's own image-processor statistics are used
    torch.testing.assert_close(bb.image_mean.flatten(), torch.tensor([0.4, 0.5, 0.6]))
    states, m, last = bb(current_pixels(2), ["push", "pick up the cube"])
    assert states.shape[0] == 2 and m.sum(1)[1] > m.sum(1)[0]


def test_a_pretrained_student_round_trips_with_its_tokenizer(model_dir, tmp_path):
    student = StudentVLA(config(model_dir)).eval()
    student.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "tokenizer" / "tokenizer.json").exists()
    again = StudentVLA.from_pretrained(tmp_path / "ckpt").eval()
    px = current_pixels(1)
    for a, b in zip(student.backbone(px, ["push"]), again.backbone(px, ["push"])):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(again.backbone.image_mean, student.backbone.image_mean)
