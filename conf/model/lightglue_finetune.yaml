# The authors' pretrained LightGlue fine-tuned on this project's data: model=lightglue_pretrained
# under its own name, so that one sweep (and one comparison table) can hold the pretrained
# LightGlue as shipped and the fine-tuned one side by side:
#   python train.py model=lightglue_finetune data=street features=disk
#   python eval.py model=lightglue_finetune ckpt_path=<that run>
defaults:
  - lightglue_pretrained
  - _self_
