# The firmware codec: host tests (gcc, warnings as errors, ASan/UBSan), the cross-check CLI,
# and the 8051 proof (SDCC -mmcs51 --model-large, the CC2530's core; sizes and measured stack).
CC ?= gcc
CFLAGS := -std=c99 -Wall -Wextra -Werror -pedantic -O1 -g -fsanitize=address,undefined \
	-fno-sanitize-recover=all
SDCC ?= sdcc
SDCCFLAGS := -mmcs51 --model-large --opt-code-size --std-c99
B := build
LIB := zigloc_msg.c zigloc_msg_names.c

.PHONY: test cli sdcc clean
test: $(B)/test_codec $(B)/test_node
	$(B)/test_codec
	$(B)/test_node

cli: $(B)/zl_cli

$(B):
	mkdir -p $(B)

$(B)/vectors.h: gen_vectors.py ../vectors/valid.json ../vectors/invalid.json | $(B)
	python3 gen_vectors.py $@

$(B)/test_codec: test_codec.c zl_text.c $(LIB) zigloc_msg.h zl_text.h $(B)/vectors.h
	$(CC) $(CFLAGS) -I$(B) -o $@ test_codec.c zl_text.c $(LIB)

$(B)/test_node: test_node.c example_node.c example_node.h $(LIB) zigloc_msg.h | $(B)
	$(CC) $(CFLAGS) -o $@ test_node.c example_node.c $(LIB)

$(B)/zl_cli: zl_cli.c zl_text.c $(LIB) zigloc_msg.h zl_text.h | $(B)
	$(CC) $(CFLAGS) -o $@ zl_cli.c zl_text.c $(LIB)

# 8051 images: the codec alone, the example node loop, and the stack probe (run in s51).
$(B)/8051/%.rel: %.c zigloc_msg.h example_node.h
	mkdir -p $(B)/8051
	$(SDCC) $(SDCCFLAGS) -c $< -o $@

$(B)/8051/lib.ihx: $(B)/8051/sdcc_lib_main.rel $(B)/8051/zigloc_msg.rel
	$(SDCC) -mmcs51 --model-large -o $@ $^

$(B)/8051/node.ihx: $(B)/8051/sdcc_node_main.rel $(B)/8051/example_node.rel $(B)/8051/zigloc_msg.rel
	$(SDCC) -mmcs51 --model-large -o $@ $^

$(B)/8051/stack.ihx: $(B)/8051/sdcc_stack_main.rel $(B)/8051/zigloc_msg.rel
	$(SDCC) -mmcs51 --model-large -o $@ $^

sdcc: $(B)/8051/lib.ihx $(B)/8051/node.ihx $(B)/8051/stack.ihx
	python3 sizes_8051.py $(B)/8051

clean:
	rm -rf $(B)
